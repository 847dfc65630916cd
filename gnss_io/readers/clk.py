"""RINEX clock files (2.00, 3.00–3.04; IGS 30 s / 5 s products) -> :class:`~gnss_io.types.PreciseClocks`.

Only the satellite clock records are read: ``AS <sat> yyyy mm dd hh mm ss.ssssss n bias [sigma ...]``
(bias in seconds). Fields are taken by whitespace, not by column, because RINEX clock 3.04
widened the name field from 4 to 9 characters and both layouts are in circulation.
Receiver (``AR``), calibration and discontinuity records are ignored.

The header must end with ``END OF HEADER``; a ``TIME SYSTEM ID`` (3.x) other than GPS/GAL is
refused (the toolkit's time is GPS). Clocks follow the IGS convention: they refer to the
ionosphere-free signal pair of each system and exclude the periodic relativistic term, like SP3.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from plumbing.errors import InputError
from gnss_io.readers.compression import read_bytes
from gnss_io.types import PreciseClocks

__all__ = ["read_rinex_clk", "read_clk_files", "merge_clocks", "crop_clocks"]

logger = logging.getLogger(__name__)

_GPS_ALIGNED = {"GPS", "GAL", "GST", "QZS", "QZSS"}
_GPS_EPOCH = np.datetime64("1980-01-06", "D")
#: |bias| above this is not a clock (satellite clocks are steered within ~1 ms); RINEX clock
#: writers use 9.999999999999E+09-like fillers for missing values.
_MAX_ABS_CLOCK_S = 1.0


def read_rinex_clk(path: Path) -> PreciseClocks:
    """Read the satellite clocks (``AS`` records) of one RINEX clock file.

    Raises
    ------
    InputError
        Missing file, no RINEX clock header, unsupported time system, malformed or truncated
        ``AS`` records, no satellite clock at all.
    """
    path = Path(path)
    # plain, gzip (.gz), Unix compress (.Z), bzip2 or zip, as IGS products are distributed
    lines = read_bytes(path).decode("ascii", errors="replace").splitlines()
    if not lines or "RINEX VERSION / TYPE" not in lines[0] or lines[0][20:21] != "C":
        raise InputError(f"{path}: not a RINEX clock file (line 1 must be 'RINEX VERSION / TYPE' of type C)")
    end = next((i for i, ln in enumerate(lines[:5000]) if "END OF HEADER" in ln[60:]), None)
    if end is None:
        raise InputError(f"{path}: RINEX clock header has no END OF HEADER")
    for ln in lines[:end]:
        if "TIME SYSTEM ID" in ln[60:]:
            ts = ln[:60].strip()
            if ts and ts not in _GPS_ALIGNED:
                raise InputError(f"{path}: RINEX clock time system {ts!r} is not supported (need GPS)")

    as_lines = [ln for ln in lines[end + 1:] if ln.startswith("AS ")]
    if not as_lines:
        raise InputError(f"{path}: RINEX clock file has no satellite clock (AS) records")
    tokens = [ln.split() for ln in as_lines]
    short = next((i for i, tk in enumerate(tokens) if len(tk) < 10), None)
    if short is not None:
        raise InputError(f"{path}: malformed or truncated AS record: {as_lines[short].strip()!r}")
    try:
        fields = np.array([tk[1:10] for tk in tokens], dtype="<U24")
        sat = np.char.replace(fields[:, 0], " ", "0")
        ymdhm = fields[:, 1:6].astype(np.int64)
        sec = fields[:, 6].astype(np.float64)
        bias = np.char.replace(np.char.upper(fields[:, 8]), "D", "E").astype(np.float64)
    except ValueError as err:
        raise InputError(f"{path}: malformed AS record ({err})") from None
    ok_date = ((ymdhm[:, 1] >= 1) & (ymdhm[:, 1] <= 12) & (ymdhm[:, 2] >= 1) & (ymdhm[:, 2] <= 31)
               & (ymdhm[:, 0] >= 1980) & (ymdhm[:, 0] < 2200))
    if not ok_date.all():
        bad = int(np.flatnonzero(~ok_date)[0])
        raise InputError(f"{path}: AS record with an impossible date: {as_lines[bad].strip()!r}")
    days = ((ymdhm[:, 0] - 1970).astype("M8[Y]").astype("M8[M]") + (ymdhm[:, 1] - 1).astype("m8[M]")).astype("M8[D]")
    days = days + (ymdhm[:, 2] - 1).astype("m8[D]")
    t = ((days - _GPS_EPOCH).astype(np.int64) * 86400.0 + ymdhm[:, 3] * 3600.0 + ymdhm[:, 4] * 60.0 + sec)
    bias[~(np.abs(bias) < _MAX_ABS_CLOCK_S)] = np.nan
    if np.any(np.char.str_len(sat) != 3):  # "G1" written without the leading zero
        sat = np.array([s[0] + s[1:].zfill(2) for s in sat.tolist()])
    if np.any(np.char.str_len(sat) != 3):
        bad = int(np.flatnonzero(np.char.str_len(sat) != 3)[0])
        raise InputError(f"{path}: AS record with an unreadable satellite id: {as_lines[bad].strip()!r}")
    sat = sat.astype("<U3")
    epochs, t_idx = np.unique(t, return_inverse=True)
    sats, s_idx = np.unique(sat, return_inverse=True)
    clk = np.full((epochs.size, sats.size), np.nan)
    clk[t_idx, s_idx] = bias
    logger.debug("%s: %d clock epochs x %d satellites", path, epochs.size, sats.size)
    return PreciseClocks(epochs, sats, clk)


def merge_clocks(parts: Sequence[PreciseClocks]) -> PreciseClocks:
    """One grid from several clock files; the later file wins where both give a value."""
    if len(parts) == 1:
        return parts[0]
    t = np.unique(np.concatenate([c.t_gps_s for c in parts]))
    sats = np.unique(np.concatenate([c.sat_id for c in parts]).astype("<U3"))
    out = np.full((t.size, sats.size), np.nan)
    for c in parts:
        ti, si = np.searchsorted(t, c.t_gps_s), np.searchsorted(sats, c.sat_id)
        sub = out[np.ix_(ti, si)]
        have = np.isfinite(c.clk_s)
        sub[have] = c.clk_s[have]
        out[np.ix_(ti, si)] = sub
    return PreciseClocks(t, sats, out)


def read_clk_files(paths: Sequence[Path]) -> PreciseClocks:
    """Read and merge several RINEX clock files."""
    return merge_clocks([read_rinex_clk(Path(p)) for p in paths])


def crop_clocks(clocks: PreciseClocks, t0_gps_s: float, t1_gps_s: float) -> PreciseClocks:
    """The clock epochs spanning ``[t0, t1]`` (one sample beyond each end, for interpolation)."""
    t = clocks.t_gps_s
    a = max(int(np.searchsorted(t, t0_gps_s, side="right")) - 2, 0)
    b = min(int(np.searchsorted(t, t1_gps_s, side="left")) + 2, t.size)
    c = clocks.clk_s[a:b]
    keep = np.any(np.isfinite(c), axis=0)
    return PreciseClocks(t[a:b].copy(), clocks.sat_id[keep], c[:, keep].copy())
