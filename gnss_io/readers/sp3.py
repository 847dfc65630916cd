"""SP3 (a/b/c/d) precise orbit files -> :class:`Sp3Orbits`, and Lagrange interpolation.

A small parser of our own instead of ``georinex.load_sp3``: georinex fills the rows of a
satellite that an epoch does not list with uninitialised memory (``np.empty``) and keeps the
SP3 "bad value" markers (position 0.000000, clock 999999.999999) as numbers. Here missing
and bad values are NaN, and positions/clocks are converted to metres and seconds once.

SP3 positions refer to the satellite centre of mass (IGS convention), unlike broadcast GPS
orbits (antenna phase centre); SP3 clocks exclude the periodic relativistic correction.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gnss_io.errors import InputError

__all__ = ["Sp3Orbits", "read_sp3", "interpolate_sp3"]

logger = logging.getLogger(__name__)

_GPS_EPOCH = dt.datetime(1980, 1, 6)
_BAD_CLOCK_US = 999999.0  # SP3: clock values >= 999999 mean "unknown"
# Time systems aligned to GPS time to the nanosecond in SP3 practice (GST is steered to GPST).
_GPS_ALIGNED = {"GPS", "GAL", "GST", "QZS", "QZSS"}


@dataclass(frozen=True)
class Sp3Orbits:
    """Precise orbits on a regular grid.

    Attributes
    ----------
    t_gps_s : (T,) epochs, GPS seconds.
    sat_id : (S,) satellite ids, sorted.
    p_ecef_m : (T, S, 3) centre-of-mass positions, ECEF (ITRF/IGS frame), m; NaN where missing.
    clk_s : (T, S) satellite clock offsets, s; NaN where missing.
    """

    t_gps_s: NDArray[np.float64]
    sat_id: NDArray[np.str_]
    p_ecef_m: NDArray[np.float64]
    clk_s: NDArray[np.float64]


def _epoch_gps_s(line: str) -> float:
    parts = line[1:].split()
    year, month, day, hour, minute = (int(x) for x in parts[:5])
    sec = float(parts[5])
    base = dt.datetime(year, month, day) - _GPS_EPOCH
    return base.days * 86400.0 + hour * 3600.0 + minute * 60.0 + sec


def read_sp3(path: Path) -> Sp3Orbits:
    """Read an SP3-a/b/c/d file (plain text).

    Raises
    ------
    InputError
        Missing file, not SP3, a time system not aligned with GPS time, fewer than two epochs.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        lines = path.read_text(encoding="ascii", errors="replace").splitlines()
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err})") from None
    if not lines or not lines[0].startswith("#") or lines[0][1:2] not in "abcd" or len(lines[0]) < 2:
        raise InputError(f"{path}: not an SP3 file (first line must start with #a/#b/#c/#d)")
    time_system = "GPS"
    for ln in lines[:40]:
        if ln.startswith("%c"):
            ts = ln[9:12].strip()
            if ts and ts != "ccc":
                time_system = ts
            break
    if time_system not in _GPS_ALIGNED:
        raise InputError(f"{path}: SP3 time system {time_system!r} is not supported (need GPS)")

    epochs: list[float] = []
    rec_epoch: list[int] = []
    rec_sat: list[str] = []
    rec_vals: list[tuple[float, float, float, float]] = []
    try:
        for ln in lines:
            tag = ln[:1]
            if tag == "*":
                epochs.append(_epoch_gps_s(ln))
            elif tag == "P" and epochs:
                sat = ln[1:4].replace(" ", "0")
                if sat[0].isdigit():  # SP3-a: "P 1" means GPS
                    sat = "G" + sat[1:]
                clk = ln[46:60].strip()
                rec_vals.append((float(ln[4:18]), float(ln[18:32]), float(ln[32:46]),
                                 float(clk) if clk else np.nan))
                rec_epoch.append(len(epochs) - 1)
                rec_sat.append(sat)
            elif ln.startswith("EOF"):
                break
    except (ValueError, IndexError) as err:
        raise InputError(f"{path}: malformed SP3 record ({err})") from None
    if len(epochs) < 2 or not rec_vals:
        raise InputError(f"{path}: SP3 file has fewer than two epochs with positions")

    sat_ids, s_idx = np.unique(np.array(rec_sat, dtype="<U3"), return_inverse=True)
    vals = np.array(rec_vals, dtype=np.float64)
    t_idx = np.array(rec_epoch, dtype=np.int64)
    pos_km = vals[:, :3]
    pos_km[np.all(pos_km == 0.0, axis=1)] = np.nan  # SP3 "bad or absent" position
    clk_us = vals[:, 3]
    clk_us[np.abs(clk_us) >= _BAD_CLOCK_US] = np.nan
    p = np.full((len(epochs), sat_ids.size, 3), np.nan)
    c = np.full((len(epochs), sat_ids.size), np.nan)
    p[t_idx, s_idx] = pos_km * 1e3
    c[t_idx, s_idx] = clk_us * 1e-6
    t = np.array(epochs, dtype=np.float64)
    if np.any(np.diff(t) <= 0):
        raise InputError(f"{path}: SP3 epochs are not increasing")
    logger.debug("%s: %d epochs x %d satellites", path, t.size, sat_ids.size)
    return Sp3Orbits(t, sat_ids, p, c)


def interpolate_sp3(
    sp3: Sp3Orbits,
    sat_id: ArrayLike,
    t_gps_s: ArrayLike,
    *,
    n_points: int = 10,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Positions by Lagrange interpolation (degree ``n_points − 1``) and clocks linearly.

    Positions are interpolated in ECEF over the ``n_points`` grid epochs centred on each query
    (10 points at 5–15 min spacing: mm-level). Clocks are interpolated linearly between the two
    neighbouring epochs: SP3 clocks are noisy and a high-degree polynomial through them rings.

    Parameters
    ----------
    sp3 : orbits.
    sat_id : (N,) satellite ids.
    t_gps_s : (N,) or scalar GPS times.

    Returns
    -------
    p_ecef_m : (N, 3), NaN where not available.
    clk_s : (N,), NaN where not available.
    valid : (N,) the position could be interpolated (satellite known, all points present,
        time inside the grid).
    """
    sat_q = np.asarray(sat_id, dtype="<U3").reshape(-1)
    t_q = np.broadcast_to(np.asarray(t_gps_s, dtype=np.float64), sat_q.shape)
    n = sat_q.shape[0]
    T = sp3.t_gps_s.shape[0]
    m = min(n_points, T)
    s = np.clip(np.searchsorted(sp3.sat_id, sat_q), 0, sp3.sat_id.size - 1)
    known = (sp3.sat_id[s] == sat_q) & (t_q >= sp3.t_gps_s[0]) & (t_q <= sp3.t_gps_s[-1])

    right = np.searchsorted(sp3.t_gps_s, np.where(known, t_q, sp3.t_gps_s[0]))
    start = np.clip(right - m // 2, 0, T - m)
    idx = start[:, None] + np.arange(m)[None, :]  # (N, m)
    tn = sp3.t_gps_s[idx]
    # Lagrange basis L_j(t) = Π_{k≠j} (t − t_k)/(t_j − t_k), evaluated for all queries at once.
    diff_t = t_q[:, None] - tn  # (N, m)
    denom = tn[:, :, None] - tn[:, None, :]  # (N, m, m)
    eye = np.eye(m, dtype=bool)
    num = np.where(eye[None], 1.0, diff_t[:, None, :])
    basis = np.prod(num, axis=2) / np.prod(np.where(eye[None], 1.0, denom), axis=2)
    pts = sp3.p_ecef_m[idx, s[:, None]]  # (N, m, 3)
    p = np.einsum("nm,nmk->nk", basis, pts)
    valid = known & np.all(np.isfinite(pts), axis=(1, 2))
    p[~valid] = np.nan

    i1 = np.clip(np.searchsorted(sp3.t_gps_s, t_q, side="right"), 1, T - 1)
    i0 = i1 - 1
    w = (t_q - sp3.t_gps_s[i0]) / (sp3.t_gps_s[i1] - sp3.t_gps_s[i0])
    clk = (1.0 - w) * sp3.clk_s[i0, s] + w * sp3.clk_s[i1, s]
    clk = np.where(known, clk, np.nan)
    return p, clk, valid
