"""Trajectory accuracy against a reference: horizontal error matched in GPS time, summary figures."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import NDArray

from gnss_io.interpolation import bracket, lerp_rows
from gnss_io.types import TruthSamples

__all__ = ["horizontal_errors_m", "HorizontalErrorStats", "error_stats_m"]


def horizontal_errors_m(t_gps_s: NDArray, p_ecef_m: NDArray, truth: TruthSamples,
                        *, max_gap_s: float = 1.0) -> NDArray[np.float64]:
    """Horizontal error (m) of each estimate vs the reference, linearly interpolated in GPS time.

    Estimates outside the reference's span, or in a reference gap longer than ``max_gap_s``,
    get NaN. Shape ``(E,)``.
    """
    t_ref = truth.t_gps_s
    idx, frac = bracket(t_ref, t_gps_s)
    t0, t1 = t_ref[idx - 1], t_ref[idx]
    ref = lerp_rows(truth.p_ecef_m, idx, frac)
    near = np.minimum(np.abs(t_gps_s - t0), np.abs(t_gps_s - t1))
    ok = (t_gps_s >= t_ref[0] - 1e-3) & (t_gps_s <= t_ref[-1] + 1e-3) & ((t1 - t0) <= max_gap_s) | (near < 1e-3)
    lat, lon, h = pymap3d.ecef2geodetic(ref[:, 0], ref[:, 1], ref[:, 2])
    d = p_ecef_m - ref
    e, n_, _u = pymap3d.uvw2enu(d[:, 0], d[:, 1], d[:, 2], lat, lon)
    err = np.hypot(e, n_)
    return np.where(ok & np.all(np.isfinite(p_ecef_m), axis=1), err, np.nan)


@dataclass(frozen=True)
class HorizontalErrorStats:
    """Summary of horizontal errors (m) over the epochs that have a reference."""

    h_rmse_m: float
    h_p50_m: float
    h_p95_m: float
    h_max_m: float
    n_matched: int


def error_stats_m(h_err_m: NDArray) -> HorizontalErrorStats:
    """RMSE, median, 95th percentile and maximum of the finite horizontal errors (m)."""
    e = h_err_m[np.isfinite(h_err_m)]
    if e.size == 0:
        nan = float("nan")
        return HorizontalErrorStats(nan, nan, nan, nan, 0)
    return HorizontalErrorStats(float(np.sqrt(np.mean(e**2))), float(np.percentile(e, 50)),
                                float(np.percentile(e, 95)), float(e.max()), int(e.size))
