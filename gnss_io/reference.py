"""The log's reference trajectory (``/ground_truth``): which point of the platform it describes and
where the GNSS antenna was at given times.

A reference describes either the body origin (the IMU; what ``fgo-sim`` writes) or the antenna
(what ``fgo-convert`` writes for receiver-side references: RTK of the same antenna, a surveyed
point). Anything that compares ranges with the reference (the labeller, ``epochs.labelling``)
needs the antenna; trajectory metrics compare like with like (``fgo.summary``).
"""

from __future__ import annotations

import numpy as np
import pymap3d
from numpy.typing import NDArray

from gnss_io.interpolation import bracket, lerp_rows
from gnss_io.types import GnssLog, TruthSamples

__all__ = ["truth_point", "reference_antenna_ecef_m"]


def truth_point(log: GnssLog) -> str:
    """Which point of the platform the log's reference describes: ``"body"`` or ``"antenna"``.

    Read from the metadata key ``x.truth_point`` when present; simulated logs (``fgo-sim``)
    reference the body origin (IMU); everything else here is a GNSS antenna solution
    (RTK of the same antenna, or a reference receiver whose lever arm the log does not carry).
    """
    declared = log.info.extra.get("truth_point", "")
    if declared in ("body", "antenna"):
        return declared
    return "body" if log.info.source == "fgo-sim" else "antenna"


def reference_antenna_ecef_m(truth: TruthSamples, t_gps_s: NDArray, *, lever_body_m: NDArray | None = None,
                             max_gap_s: float = 1.0) -> NDArray[np.float64]:
    """Antenna position (E, 3) ECEF m at the times ``t_gps_s`` (E,) GPS s from the reference samples.

    Positions are interpolated linearly in GPS time between the two samples around each time;
    times outside the reference's span or inside a gap longer than ``max_gap_s`` get NaN (a
    time within 1 ms of a sample takes that sample). A single sample (a static point) serves
    every time. With ``lever_body_m`` (3,) (antenna in the body frame, m; the reference is the
    body origin) the antenna is ``p + R_ecef_enu · R_enu_body · lever``, the attitude taken
    from the nearer sample's ``q_enu_body_wxyz``; NaN where that attitude is unknown.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    j, frac = bracket(truth.t_gps_s, t)
    p = lerp_rows(truth.p_ecef_m, j, frac)
    nearest = np.where(frac < 0.5, j - 1, j) if len(truth) > 1 else np.zeros(t.size, dtype=np.intp)
    if len(truth) > 1:
        t_ref, t0, t1 = truth.t_gps_s, truth.t_gps_s[j - 1], truth.t_gps_s[j]
        inside = (t >= t_ref[0]) & (t <= t_ref[-1]) & ((t1 - t0) <= max_gap_s)
        at_sample = np.minimum(np.abs(t - t0), np.abs(t - t1)) < 1e-3
        p[~(inside | at_sample)] = np.nan
    if lever_body_m is None or not np.any(np.asarray(lever_body_m) != 0.0):
        return p
    q = truth.q_enu_body_wxyz[nearest]
    known = np.all(np.isfinite(q), axis=1) & np.all(np.isfinite(p), axis=1)
    out = np.full_like(p, np.nan)
    if known.any():
        from scipy.spatial.transform import Rotation  # here: scipy.spatial costs ~1 s of fgo-run's start-up

        lever_enu = Rotation.from_quat(q[known][:, [1, 2, 3, 0]]).apply(np.asarray(lever_body_m, dtype=np.float64))
        lat, lon, _h = pymap3d.ecef2geodetic(p[known, 0], p[known, 1], p[known, 2])
        dx, dy, dz = pymap3d.enu2uvw(lever_enu[:, 0], lever_enu[:, 1], lever_enu[:, 2], lat, lon)
        out[known] = p[known] + np.column_stack([dx, dy, dz])
    return out
