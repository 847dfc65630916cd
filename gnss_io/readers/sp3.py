"""SP3 (a/b/c/d) precise orbit files -> :class:`~gnss_io.types.PreciseOrbits`.

A small parser of our own instead of ``georinex.load_sp3``: georinex fills the rows of a
satellite that an epoch does not list with uninitialised memory (``np.empty``) and keeps the
SP3 "bad value" markers (position 0.000000, clock 999999.999999) as numbers. Here missing
and bad values are NaN, and positions/clocks are converted to metres and seconds once.

Format (SP3-c: Hilla 2010; SP3-d: Hilla 2016): line 1 ``#c``/``#d`` with the number of epochs
in columns 33–39; ``+`` lines with the number of satellites (columns 4–6 of the first, up to
999 in SP3-d, any number of ``+`` lines) and their ids, 17 per line; ``%c`` with the time
system; SP3-d allows any number of ``/*`` comment lines. Body: ``*`` epoch lines, ``P``
position/clock records (km, µs), optional ``EP`` / ``V`` / ``EV`` records (ignored: velocities
are derived from the interpolating polynomial, correlations are not used), ``EOF``.

SP3 positions refer to the satellite centre of mass (IGS convention), unlike broadcast GPS
orbits (antenna phase centre); SP3 clocks exclude the periodic relativistic correction.
"""

from __future__ import annotations

import datetime as dt
import logging
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from plumbing.errors import InputError
from gnss_io.readers.compression import read_bytes
from gnss_io.types import PreciseOrbits

__all__ = ["Sp3Orbits", "read_sp3", "read_sp3_files", "merge_sp3", "interpolate_sp3", "crop_sp3"]

logger = logging.getLogger(__name__)

#: Former name of :class:`gnss_io.types.PreciseOrbits` (the reader's result).
Sp3Orbits = PreciseOrbits

_GPS_EPOCH = dt.datetime(1980, 1, 6)
_BAD_CLOCK_US = 999999.0  # SP3: clock values >= 999999 mean "unknown"
# Time systems aligned to GPS time to the nanosecond in SP3 practice (GST is steered to GPST).
_GPS_ALIGNED = {"GPS", "GAL", "GST", "QZS", "QZSS"}
#: Largest header counts we believe: a 1-s orbit file for a week has 604,800 epochs; SP3-d
#: limits the satellite count to three digits.
_MAX_EPOCHS = 1_000_000
_MAX_SATS = 999


def _epoch_gps_s(line: str) -> float:
    parts = line[1:].split()
    year, month, day, hour, minute = (int(x) for x in parts[:5])
    sec = float(parts[5])
    base = dt.datetime(year, month, day) - _GPS_EPOCH
    return base.days * 86400.0 + hour * 3600.0 + minute * 60.0 + sec


def _header_counts(path: Path, lines: list[str]) -> tuple[int, int, int]:
    """(announced epochs, announced satellites, index of the first body line)."""
    try:
        n_epochs = int(lines[0][32:39])
    except (ValueError, IndexError):
        raise InputError(f"{path}: SP3 line 1 has no number of epochs (columns 33-39)") from None
    plus = [i for i, ln in enumerate(lines[:2000]) if ln.startswith("+ ")]
    if not plus:
        raise InputError(f"{path}: SP3 header has no '+' satellite list")
    try:
        n_sats = int(lines[plus[0]][3:6])
    except ValueError:
        raise InputError(f"{path}: SP3 '+' line has no number of satellites (columns 4-6)") from None
    if not 1 <= n_epochs <= _MAX_EPOCHS:
        raise InputError(f"{path}: SP3 header announces {n_epochs} epochs (expected 1..{_MAX_EPOCHS})")
    if not 1 <= n_sats <= _MAX_SATS:
        raise InputError(f"{path}: SP3 header announces {n_sats} satellites (expected 1..{_MAX_SATS})")
    listed = "".join(lines[i][9:60] for i in plus)
    ids = [listed[k:k + 3] for k in range(0, len(listed), 3)]
    ids = [s for s in ids if s.strip() and s.strip() not in ("0", "00")]
    if len(ids) < n_sats:
        raise InputError(f"{path}: SP3 header announces {n_sats} satellites but lists {len(ids)}")
    body = next((i for i, ln in enumerate(lines) if ln.startswith("*")), len(lines))
    return n_epochs, n_sats, body


def read_sp3(path: Path) -> PreciseOrbits:
    """Read an SP3-a/b/c/d file (plain text).

    Raises
    ------
    InputError
        Missing file, not SP3, a time system not aligned with GPS time, absurd header counts,
        a truncated file (fewer epochs than the header announces), fewer than two epochs.
    """
    path = Path(path)
    # plain, gzip (.gz), Unix compress (.Z), bzip2 or zip, as IGS products are distributed
    lines = read_bytes(path).decode("ascii", errors="replace").splitlines()
    if not lines or len(lines[0]) < 2 or not lines[0].startswith("#") or lines[0][1:2] not in "abcd":
        raise InputError(f"{path}: not an SP3 file (first line must start with #a/#b/#c/#d)")
    n_announced, _n_sats, body = _header_counts(path, lines)
    time_system = "GPS"
    for ln in lines[:body]:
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
    seen_eof = False
    i = body
    try:
        for i in range(body, len(lines)):
            ln = lines[i]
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
                seen_eof = True
                break
            # 'EP', 'V', 'EV' records and blank lines: not used (see the module docstring)
    except (ValueError, IndexError) as err:
        if i == len(lines) - 1:  # the last line, cut short: a truncated download or copy
            raise InputError(f"{path}: truncated SP3 file: the last line (line {i + 1}) is cut short") from None
        raise InputError(f"{path}: malformed SP3 record at line {i + 1} ({err})") from None
    if not seen_eof:
        last = next((j for j in range(len(lines) - 1, body - 1, -1) if lines[j].strip()), body)
        if lines[last].startswith("P") and len(lines[last].rstrip()) < 60:
            raise InputError(f"{path}: truncated SP3 file: the last line (line {last + 1}) is cut short")
        if len(epochs) >= n_announced:
            logger.warning("%s: SP3 file has no EOF line; reading its %d epochs", path, len(epochs))
    if len(epochs) < n_announced:
        raise InputError(f"{path}: truncated SP3 file: header announces {n_announced} epochs, "
                         f"found {len(epochs)}{'' if seen_eof else ' and no EOF line'}")
    if len(epochs) > n_announced:
        logger.warning("%s: SP3 file has %d epochs, its header announces %d; reading all",
                       path, len(epochs), n_announced)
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
    return PreciseOrbits(t, sat_ids, p, c)


def merge_sp3(parts: Sequence[PreciseOrbits]) -> PreciseOrbits:
    """One grid from several files (e.g. consecutive days): union of epochs and satellites.

    Where two files give the same epoch (a day boundary written by both), the later file in
    ``parts`` wins for the satellites it has.
    """
    if len(parts) == 1:
        return parts[0]
    t = np.unique(np.concatenate([o.t_gps_s for o in parts]))
    sats = np.unique(np.concatenate([o.sat_id for o in parts]).astype("<U3"))
    p = np.full((t.size, sats.size, 3), np.nan)
    c = np.full((t.size, sats.size), np.nan)
    for o in parts:
        ti = np.searchsorted(t, o.t_gps_s)
        si = np.searchsorted(sats, o.sat_id)
        have = np.isfinite(o.p_ecef_m[..., 0])
        sub_p, sub_c = p[ti][:, si], c[ti][:, si]
        sub_p[have] = o.p_ecef_m[have]
        sub_c[np.isfinite(o.clk_s)] = o.clk_s[np.isfinite(o.clk_s)]
        p[np.ix_(ti, si)] = sub_p
        c[np.ix_(ti, si)] = sub_c
    return PreciseOrbits(t, sats, p, c)


def read_sp3_files(paths: Sequence[Path]) -> PreciseOrbits:
    """Read and merge several SP3 files (see :func:`merge_sp3`)."""
    return merge_sp3([read_sp3(Path(p)) for p in paths])


def crop_sp3(orbits: PreciseOrbits, t0_gps_s: float, t1_gps_s: float, *, margin_epochs: int = 8) -> PreciseOrbits:
    """The epochs spanning ``[t0, t1]`` plus ``margin_epochs`` on each side (what the
    interpolation around the ends needs), and only satellites with a position in them."""
    t = orbits.t_gps_s
    a = max(int(np.searchsorted(t, t0_gps_s, side="right")) - 1 - margin_epochs, 0)
    b = min(int(np.searchsorted(t, t1_gps_s, side="left")) + 1 + margin_epochs, t.size)
    p, c = orbits.p_ecef_m[a:b], orbits.clk_s[a:b]
    keep = np.any(np.isfinite(p[..., 0]), axis=0)
    return PreciseOrbits(t[a:b].copy(), orbits.sat_id[keep], p[:, keep].copy(), c[:, keep].copy())


def interpolate_sp3(
    sp3: PreciseOrbits,
    sat_id: ArrayLike,
    t_gps_s: ArrayLike,
    *,
    n_points: int = 10,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Positions by Lagrange interpolation (degree ``n_points − 1``) and clocks linearly.

    Thin wrapper of :func:`gnss_io.precise.interpolate_orbits` (which also gives velocities).

    Parameters
    ----------
    sp3 : orbits.
    sat_id : (N,) satellite ids.
    t_gps_s : (N,) or scalar GPS times.

    Returns
    -------
    p_ecef_m : (N, 3), NaN where not available.
    clk_s : (N,), NaN where not available (raw SP3 clock: no relativity, no group delay).
    valid : (N,) the position could be interpolated (satellite known, all points present,
        time inside the grid).
    """
    from gnss_io.precise import interpolate_orbits

    p, _v, clk, valid = interpolate_orbits(sp3, sat_id, t_gps_s, n_points=n_points)
    return p, clk, valid
