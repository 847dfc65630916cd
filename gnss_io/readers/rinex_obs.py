"""RINEX 2.11 / 3.0x / 4.00 observation files -> :class:`~gnss_io.types.ObservationTable`.

A vectorised fixed-width reader: the file (plain or compressed, see
:mod:`gnss_io.readers.compression`) is split into lines once; one Python pass over the *epoch
lines* follows the record counts (epoch flags, event records, continuation lines); every
satellite record of the file is then laid into one 2-D byte array and the 16-character
observation fields (F14.3 value, LLI, signal strength) are decoded with numpy column
operations — no Python loop over observations.

Observation codes are renamed once, here: RINEX 2 ``C1``/``P1``/``C2``/``P2``/``C5``/``C7``
become the RINEX 3 signals ``1C``/``1P``/``2C``/``2P``/``5X``/``7X``; RINEX 3/4 codes
(``C1C``, ``L2W``, ``D7I`` ...) keep their band and attribute. One row per
(epoch, satellite, signal) that has a pseudorange, ordered by epoch, satellite id and
observation code (the order of the georinex-based reader this one replaced; that reader is
kept as :func:`read_rinex_obs_georinex`, the reference of the tests and benchmarks only).

Epoch flags: 0 and 1 are observation epochs; the special records after a flag 2–5 epoch line
(header lines of a moved antenna, new site, header change, external event) are skipped, except
that new ``# / TYPES OF OBSERV`` / ``SYS / # / OBS TYPES`` lines in them apply from there on;
the records after a flag 6 line are cycle-slip records, not observations, and are skipped.
Numbers are decoded exactly as Python's ``float`` would (digits / 10**decimals, both exact in
float64, so the correctly rounded division gives the same double).
"""

from __future__ import annotations

import logging
import re
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plumbing.errors import InputError
from gnss_io.readers.compression import read_bytes
from gnss_io.signals import carrier_frequency_hz
from gnss_io.types import GPS_UNIX_OFFSET_S, ObservationTable

__all__ = ["read_rinex_obs", "read_rinex_obs_georinex", "RINEX2_SIGNALS"]

logger = logging.getLogger(__name__)

#: RINEX 2 pseudorange code -> RINEX 3 signal (band + attribute)
RINEX2_SIGNALS = {"C1": "1C", "P1": "1P", "C2": "2C", "P2": "2P", "C5": "5X", "C6": "6X", "C7": "7X", "C8": "8X"}
_RINEX2_COMPANIONS = {"1C": ("L1", "D1", "S1"), "1P": ("L1", "D1", "S1"), "2C": ("L2", "D2", "S2"),
                      "2P": ("L2", "D2", "S2"), "5X": ("L5", "D5", "S5"), "6X": ("L6", "D6", "S6"),
                      "7X": ("L7", "D7", "S7"), "8X": ("L8", "D8", "S8")}

# A system has fewer than 100 defined RINEX 3 codes (GPS: 4 types x 22 signals); the bound keeps a
# corrupt count (e.g. 99,999) from sizing any array.
_MAX_OBS_TYPES = 200
_FIELD = 16  # F14.3 value + LLI + signal strength
_SUPPORTED_TIME_SYSTEMS = ("GPS", "GAL", "BDT", "QZS")
_DEFAULT_TIME_SYSTEM = {"G": "GPS", "M": "GPS", " ": "GPS", "S": "GPS", "R": "GLO", "E": "GAL", "C": "BDT",
                        "J": "QZS", "I": "IRN"}
_SYSTEM_LETTERS = b"GRECJSI"
# BDT = GPST - 14 s (BDT week 0 began at GPS week 1356 + 14 s)
_BDT_TO_GPST_S = 14.0
_POW10 = 10 ** np.arange(19, dtype=np.int64)
_CHUNK_FIELDS = 1 << 20
_CHUNK_RECORDS = 50_000
_NUMBER_CHAR = np.zeros(256, dtype=bool)
_NUMBER_CHAR[np.frombuffer(b"0123456789 -.", dtype=np.uint8)] = True


@dataclass(frozen=True)
class _ObsTypes:
    """Observation codes in record order: one list for RINEX 2, one per system for RINEX 3/4."""

    by_system: tuple[tuple[str, tuple[str, ...]], ...]  # (("G", ("C1C", "L1C", ...)), ...); v2: (("*", ...),)
    scale: tuple[tuple[str, str, float], ...] = ()       # (system, code, divisor) from SYS / SCALE FACTOR

    def codes(self, system: str) -> tuple[str, ...] | None:
        for s, c in self.by_system:
            if s == system or s == "*":
                return c
        return None


@dataclass(frozen=True)
class _Header:
    version: float
    system: str          # header satellite system letter (column 41), " " if blank
    time_system: str
    types: _ObsTypes
    n_lines: int         # header lines including END OF HEADER


def read_rinex_obs(path: Path, *, glonass_slots: dict[str, int] | None = None,
                   accept_truncated: bool = False) -> ObservationTable:
    """Read a RINEX observation file.

    Parameters
    ----------
    path : RINEX 2.11, 3.0x or 4.00 observation file; plain, Hatanaka (``.crx``/``.##d``) and/or
        gzip/``.Z``/bz2/zip compressed.
    glonass_slots : GLONASS FDMA channel per satellite id (``{"R01": 1, ...}``), e.g. from the
        navigation records; GLONASS carrier frequencies stay NaN for satellites without one.
    accept_truncated : a file that ends inside an epoch is an error by default; with this, the
        incomplete last epoch is dropped with one warning and the complete epochs are kept.

    Returns
    -------
    ObservationTable with times in GPS seconds. RINEX files in another time system
    (``GLO``/``UTC``/``IRN``) are rejected rather than silently shifted.

    Raises
    ------
    InputError
        On a missing, empty, truncated or malformed file (with the offending line number).
    """
    path = Path(path)
    text = read_bytes(path)
    lines = text.split(b"\n")
    ends_with_newline = text.endswith(b"\n")
    if ends_with_newline:
        lines.pop()  # split leaves an empty string after the final newline
    grid = _LineGrid.of(text, len(lines))
    hdr = _parse_header(lines, path)
    v3 = hdr.version >= 3.0
    walk = _walk_epochs(lines, hdr, path, ends_with_newline, accept_truncated)
    if walk.n_epochs == 0:
        raise InputError(f"{path}: RINEX file holds no observation epochs")

    epoch_t = _epoch_times_gps_s(grid, walk.epoch_line, v3, path)
    if hdr.time_system == "BDT":
        epoch_t = epoch_t + _BDT_TO_GPST_S
    step = np.diff(epoch_t)
    if np.any(step < 0):
        k = int(np.argmax(step < 0))
        raise InputError(f"{path}: epoch times go backwards: line {walk.epoch_line[k + 1] + 1} is earlier "
                         f"than line {walk.epoch_line[k] + 1}")
    # Some receivers and loggers write an epoch twice; the first copy is kept (hard but valid data).
    repeated = np.concatenate([[False], step == 0])
    if repeated.any():
        k = int(np.argmax(repeated))
        logger.warning("%s: %d repeated epochs ignored (the first copy is kept; e.g. line %d)", path.name,
                       int(repeated.sum()), walk.epoch_line[k] + 1)

    parts = []
    for seg, types in enumerate(walk.segment_types):
        epochs = np.flatnonzero(walk.epoch_segment == seg)
        # chunks of about _CHUNK_RECORDS satellite records bound the memory of the byte blocks
        chunk_of = np.cumsum(walk.epoch_nsat[epochs]) // _CHUNK_RECORDS
        for chunk in np.split(epochs, np.flatnonzero(np.diff(chunk_of)) + 1) if epochs.size else []:
            parts.append(_decode_segment(grid, hdr, types, walk, chunk, path))
    rows = _Rows.concatenate(parts)
    if repeated.any():
        rows = rows.take(np.flatnonzero(~repeated[rows.epoch]))
    if rows.pr_m.size == 0:
        raise InputError(f"{path}: no valid pseudoranges")

    # rows ordered by (epoch, satellite, observation code), duplicates of one satellite in an epoch dropped
    # one int64 key: epoch | system letter, PRN (14 bits) | code rank (9 bits: < 10 x 26 codes); sorts like the strings
    sat_u8 = rows.sat_id.view(np.uint8).reshape(-1, 3).astype(np.int64)
    sat_code = sat_u8[:, 0] * 100 + (sat_u8[:, 1] - 48) * 10 + (sat_u8[:, 2] - 48)
    key = (rows.epoch << 23) | (sat_code << 9) | rows.code_rank
    order = np.argsort(key, kind="stable")
    rows = rows.take(order)
    key = key[order]
    dup = np.zeros(key.size, dtype=bool)
    dup[1:] = key[1:] == key[:-1]
    if dup.any():
        logger.warning("%s: %d repeated satellite records in an epoch ignored (the first is kept)",
                       path.name, int(dup.sum()))
        rows = rows.take(np.flatnonzero(~dup))

    counts = np.bincount(rows.epoch, minlength=walk.n_epochs)
    keep_epoch = counts > 0
    start = np.concatenate([[0], np.cumsum(counts[keep_epoch])]).astype(np.int64)
    sat = _ascii_to_str(rows.sat_id)
    sig = _ascii_to_str(rows.signal)
    slots = None
    if glonass_slots:
        is_glo = rows.sat_id.view(np.uint8).reshape(-1, 3)[:, 0] == ord("R")
        slots = np.zeros(sat.size)
        glo_ids, inverse = np.unique(sat[is_glo], return_inverse=True)
        slots[is_glo] = np.array([glonass_slots.get(s, np.nan) for s in glo_ids], dtype=float)[inverse]
    freq = carrier_frequency_hz(sat, sig, slots)
    nan = np.full(sat.size, np.nan)
    table = ObservationTable(
        epoch_t_gps_s=epoch_t[keep_epoch].astype(np.float64),
        epoch_start=start,
        sat_id=sat,
        signal=sig,
        freq_hz=freq,
        pr_m=rows.pr_m,
        cp_cyc=rows.cp_cyc,
        doppler_hz=rows.doppler_hz,
        cn0_dbhz=rows.cn0_dbhz,
        pr_std_m=nan.copy(),
        cp_std_cyc=nan.copy(),
        doppler_std_hz=nan.copy(),
        lock_s=nan.copy(),
        lli=rows.lli.astype(np.int32),
    )
    logger.info("%s: %d epochs, %d observations", path.name, table.n_epochs, table.n_obs)
    return table


# --------------------------------------------------------------------------- header

def _parse_header(lines: list[bytes], path: Path) -> _Header:
    if not lines or not lines[0].strip():
        raise InputError(f"{path}: empty file" if not lines else f"{path}: not a RINEX file (blank first line)")
    first = _text(lines[0])
    if first[60:80].strip() != "RINEX VERSION / TYPE":
        raise InputError(f"{path}: not a RINEX file (line 1 is not a RINEX VERSION / TYPE record)")
    try:
        version = float(first[0:9])
    except ValueError:
        raise InputError(f"{path}: line 1: unreadable RINEX version {first[0:9].strip()!r}") from None
    if not 2.0 <= version < 5.0:
        raise InputError(f"{path}: RINEX version {version:g} is not supported (2.x, 3.x and 4.x are)")
    if first[20:21] != "O":
        kind = first[20:40].strip() or "blank"
        raise InputError(f"{path}: not a RINEX observation file (file type {kind!r})")
    system = first[40:41] or " "
    end = None
    for i, raw in enumerate(lines):
        if raw[60:80].rstrip() == b"END OF HEADER" or raw.strip() == b"END OF HEADER":  # some writers misplace it
            end = i
            break
    if end is None:
        raise InputError(f"{path}: RINEX header has no END OF HEADER line (truncated or not RINEX)")
    header_lines = lines[1:end]
    types = _parse_obs_types(header_lines, version, path, first_line_no=2, previous=None)
    if types is None:
        raise InputError(f"{path}: RINEX header declares no observation types")
    time_system = ""
    for k, raw in enumerate(header_lines):
        if raw[60:80].rstrip() == b"TIME OF FIRST OBS":
            time_system = _text(raw[48:51]).strip()
            break
    time_system = time_system or _DEFAULT_TIME_SYSTEM.get(system, "GPS")
    if time_system not in _SUPPORTED_TIME_SYSTEMS:
        raise InputError(f"{path}: time system {time_system!r} is not supported (GPS time expected)")
    return _Header(version, system, time_system, types, end + 1)


def _parse_obs_types(header_lines: list[bytes], version: float, path: Path, first_line_no: int,
                     previous: _ObsTypes | None) -> _ObsTypes | None:
    """Observation types (and scale factors) declared in ``header_lines``; None if none are.

    In a header change (event flag 4) RINEX 3 may redeclare only some systems: the others keep
    ``previous``.
    """
    v3 = version >= 3.0
    label = b"SYS / # / OBS TYPES" if v3 else b"# / TYPES OF OBSERV"
    declared: dict[str, tuple[int, list[str], int]] = {}  # system -> (count, codes, line number)
    current = None
    for k, raw in enumerate(header_lines):
        if raw[60:80].rstrip() != label:
            continue
        line_no = first_line_no + k
        text = _text(raw[:60])
        head = text[0:1] if v3 else "*"
        count_field = text[3:6] if v3 else text[0:6]
        if (v3 and head.strip()) or (not v3 and count_field.strip()):
            try:
                count = int(count_field)
            except ValueError:
                raise InputError(f"{path}: line {line_no}: unreadable number of observation types "
                                 f"{count_field.strip()!r}") from None
            if not 0 < count <= _MAX_OBS_TYPES:
                raise InputError(f"{path}: line {line_no}: {count} observation types declared "
                                 f"(at most {_MAX_OBS_TYPES} are plausible)")
            current = head
            declared[current] = (count, [], line_no)
        elif current is None:
            raise InputError(f"{path}: line {line_no}: observation-type continuation line without a first line")
        codes = text[7:60].split() if v3 else text[6:60].split()
        declared[current][1].extend(codes)
        if len(declared[current][1]) > declared[current][0]:
            raise InputError(f"{path}: line {line_no}: more observation types listed than the "
                             f"{declared[current][0]} declared")
    if not declared:
        return previous
    for system, (count, codes, line_no) in declared.items():
        if len(codes) != count:
            raise InputError(f"{path}: line {line_no}: {count} observation types declared but {len(codes)} listed")
        bad = [c for c in codes if not re.fullmatch(r"[A-Z]\d[A-Z]" if v3 else r"[A-Z][0-9A-Z]", c)]
        if bad:
            raise InputError(f"{path}: line {line_no}: unknown observation code {bad[0]!r}")
    by_system = {s: tuple(c) for s, c in (previous.by_system if previous else ())}
    by_system.update({s: tuple(codes) for s, (_, codes, _) in declared.items()})
    scale = _parse_scale_factors(header_lines, by_system, path, first_line_no) if v3 else ()
    return _ObsTypes(tuple(sorted(by_system.items())), scale)


def _parse_scale_factors(header_lines: list[bytes], by_system: dict[str, tuple[str, ...]], path: Path,
                         first_line_no: int) -> tuple[tuple[str, str, float], ...]:
    """RINEX 3 ``SYS / SCALE FACTOR``: stored observations are to be divided by 1, 10, 100 or 1000."""
    out: list[tuple[str, str, float]] = []
    current: tuple[str, float, int] | None = None
    for k, raw in enumerate(header_lines):
        if raw[60:80].rstrip() != b"SYS / SCALE FACTOR":
            continue
        text = _text(raw[:60])
        if text[0:1].strip():
            try:
                factor = float(int(text[2:6]))
                n = int(text[8:10] or 0) if text[8:10].strip() else 0
            except ValueError:
                raise InputError(f"{path}: line {first_line_no + k}: unreadable SYS / SCALE FACTOR") from None
            if factor not in (1.0, 10.0, 100.0, 1000.0):
                raise InputError(f"{path}: line {first_line_no + k}: scale factor {factor:g} is not 1, 10, 100 or 1000")
            current = (text[0], factor, n)
            codes = text[10:60].split()
            if n == 0:  # no list: every type of the system
                codes = list(by_system.get(text[0], ()))
        elif current is None:
            continue
        else:
            codes = text[10:60].split()
        out.extend((current[0], c, current[1]) for c in codes)
    return tuple(out)


# --------------------------------------------------------------------------- epoch walk

@dataclass(frozen=True)
class _Walk:
    """Where the observation epochs and their satellite records are in ``lines``."""

    epoch_line: np.ndarray      # (E,) line index of each observation epoch line
    epoch_nsat: np.ndarray      # (E,) satellites in it
    epoch_segment: np.ndarray   # (E,) index into segment_types
    sat_ids_v2: bytes           # RINEX 2: the epoch lines' satellite lists, 3 bytes per satellite, in file order
    segment_types: tuple[_ObsTypes, ...]

    @property
    def n_epochs(self) -> int:
        return int(self.epoch_line.size)


def _walk_epochs(lines: list[bytes], hdr: _Header, path: Path, ends_with_newline: bool,
                 accept_truncated: bool) -> _Walk:
    """Follow the record counts of every epoch line (one Python step per epoch, not per observation)."""
    v3 = hdr.version >= 3.0
    n_lines = len(lines)
    types = hdr.types
    segment_types = [types]
    lines_per_sat = 1 if v3 else -(-len(types.codes("*")) // 5)
    epoch_line: list[int] = []
    epoch_nsat: list[int] = []
    epoch_segment: list[int] = []
    sat_lists: list[bytes] = []
    i = hdr.n_lines
    truncated_at = None
    while i < n_lines:
        ln = lines[i].rstrip(b"\r")  # CRLF files: only the lines read here need it
        if not ln.strip():
            i += 1  # blank lines between epochs carry nothing
            continue
        if v3:
            if ln[:1] != b">":
                raise InputError(f"{path}: line {i + 1}: expected an epoch line starting with '>', got "
                                 f"{_text(ln[:20]).rstrip()!r}")
            flag_b, nsat_b, min_len = ln[31:32], ln[32:35], 35
        else:
            flag_b, nsat_b, min_len = ln[28:29], ln[29:32], 32
        if len(ln) < min_len and i == n_lines - 1 and not ends_with_newline:
            truncated_at = i
            break
        if flag_b == b" ":
            flag_b = b"0"  # a blank flag is 0, as RTKLIB reads it
        if not flag_b.isdigit() or int(flag_b) > 6:
            raise InputError(f"{path}: line {i + 1}: not an epoch line (epoch flag {_text(flag_b)!r})")
        flag = int(flag_b)
        try:
            nsat = int(nsat_b) if nsat_b.strip() else 0
        except ValueError:
            raise InputError(f"{path}: line {i + 1}: unreadable number of satellites {_text(nsat_b)!r}") from None
        if nsat < 0:
            raise InputError(f"{path}: line {i + 1}: negative number of satellites")
        if 2 <= flag <= 5:
            # nsat special records follow; a header change may redeclare the observation types
            block = lines[i + 1:i + 1 + nsat]
            if len(block) < nsat:
                truncated_at = i
                break
            if flag == 4:
                new = _parse_obs_types(block, hdr.version, path, i + 2, types)
                if new is not None and new != types:
                    types = new
                    segment_types.append(types)
                    lines_per_sat = 1 if v3 else -(-len(types.codes("*")) // 5)
            i += 1 + nsat
            continue
        n_list = 0 if v3 else max(0, -(-nsat // 12) - 1)  # RINEX 2 satellite-list continuation lines
        end = i + 1 + n_list + nsat * lines_per_sat
        if end > n_lines:
            truncated_at = i
            break
        if end == n_lines and not ends_with_newline and not _complete_last_line(lines[-1], v3, nsat):
            truncated_at = i
            break
        if flag != 6:  # 6: cycle-slip records, not observations
            epoch_line.append(i)
            epoch_nsat.append(nsat)
            epoch_segment.append(len(segment_types) - 1)
            if not v3:
                sats = ln[32:68].ljust(36)[:3 * min(nsat, 12)]
                for c in range(n_list):
                    left = nsat - 12 * (c + 1)
                    sats += lines[i + 1 + c].rstrip(b"\r")[32:68].ljust(36)[:3 * min(left, 12)]
                sat_lists.append(sats)
        i = end
    if truncated_at is not None:
        last = (f"the last complete epoch is at line {epoch_line[-1] + 1} "
                f"({_text(lines[epoch_line[-1]][:29]).strip()})" if epoch_line
                else "no epoch is complete")
        msg = (f"{path}: file truncated inside the epoch at line {truncated_at + 1} "
               f"({_text(lines[truncated_at][:29]).strip()}); {last}")
        if not accept_truncated:
            raise InputError(f"{msg}; pass --accept-truncated to use the complete epochs")
        logger.warning("%s (incomplete epoch dropped)", msg)
    return _Walk(np.asarray(epoch_line, dtype=np.int64), np.asarray(epoch_nsat, dtype=np.int64),
                 np.asarray(epoch_segment, dtype=np.int64), b"".join(sat_lists), tuple(segment_types))


def _complete_last_line(ln: bytes, v3: bool, nsat: int) -> bool:
    """Whether the unterminated last line of a file ends on a field boundary.

    Writers strip trailing blanks, so a complete line may stop after a value (14), its LLI (15)
    or its signal strength (16 characters into a field); any other length cut a value short.
    """
    n = len(ln) - (3 if v3 else 0)
    return n >= 0 and (n % _FIELD) in (0, 14, 15)


# --------------------------------------------------------------------------- fixed-width blocks

@dataclass(frozen=True)
class _LineGrid:
    """Where every line of the file starts and how long it is (without its CR/LF)."""

    buf: np.ndarray     # (B,) uint8, the whole file
    start: np.ndarray   # (L,) int64 byte offset of each line
    length: np.ndarray  # (L,) int64

    @staticmethod
    def of(text: bytes, n_lines: int) -> "_LineGrid":
        buf = np.frombuffer(text, dtype=np.uint8)
        newline = np.flatnonzero(buf == 10)
        start = np.concatenate([[0], newline + 1])[:n_lines]
        end = np.concatenate([newline, [buf.size]])[:n_lines]
        cr = (end > start) & (buf[np.maximum(end - 1, 0)] == 13)
        return _LineGrid(buf, start, end - cr - start)

    def block(self, line_idx: np.ndarray, width: int) -> np.ndarray:
        """Lines ``line_idx`` as a (len(line_idx), width) byte array, blank-padded or cut to ``width``."""
        col = np.arange(width, dtype=np.int64)
        start = self.start[line_idx]
        inside = col[None, :] < self.length[line_idx][:, None]
        out = np.take(self.buf, start[:, None] + col[None, :], mode="clip")
        out[~inside] = 32
        return out


# --------------------------------------------------------------------------- epoch times

def _epoch_times_gps_s(grid: "_LineGrid", epoch_line: np.ndarray, v3: bool, path: Path) -> np.ndarray:
    """GPS seconds of every epoch line, from its calendar fields (0.1 µs resolution)."""
    block = grid.block(epoch_line, 29)
    if v3:  # "> YYYY MM DD HH MM SS.SSSSSSS"
        spans = ((2, 6), (7, 9), (10, 12), (13, 15), (16, 18))
        sec_span = (18, 29)
    else:   # " YY MM DD HH MM SS.SSSSSSS"
        spans = ((1, 3), (4, 6), (7, 9), (10, 12), (13, 15))
        sec_span = (15, 26)
    parts = []
    for a, b in spans:
        val, bad = _parse_numbers(block[:, a:b])
        bad |= np.isnan(val) | (val != np.floor(val))
        _raise_bad(bad, epoch_line, path, "unreadable epoch date/time")
        parts.append(val.astype(np.int64))
    sec, bad = _parse_numbers(block[:, sec_span[0]:sec_span[1]])
    _raise_bad(bad | np.isnan(sec), epoch_line, path, "unreadable epoch seconds")
    year, month, day, hour, minute = parts
    if not v3:
        year = np.where(year < 80, year + 2000, year + 1900)
    days_in_month = np.array([31, 28, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31])
    leap = ((year % 4 == 0) & (year % 100 != 0)) | (year % 400 == 0)
    month_ok = (month >= 1) & (month <= 12)
    dim = days_in_month[np.clip(month, 1, 12) - 1] + ((month == 2) & leap)
    bad = ~month_ok | (day < 1) | (day > dim) | (hour > 23) | (minute > 59) | (sec < 0) | (sec >= 61) | (year < 1980)
    _raise_bad(bad, epoch_line, path, "impossible epoch date/time")
    days = _days_since_gps_epoch(year, month, day)
    return days * 86400.0 + hour * 3600.0 + minute * 60.0 + sec


def _days_since_gps_epoch(year: np.ndarray, month: np.ndarray, day: np.ndarray) -> np.ndarray:
    """Days from 1980-01-06 (proleptic Gregorian; H. Hinnant's days_from_civil)."""
    y = year - (month <= 2)
    era = np.floor_divide(y, 400)
    yoe = y - era * 400
    mp = (month + 9) % 12
    doy = (153 * mp + 2) // 5 + day - 1
    doe = yoe * 365 + yoe // 4 - yoe // 100 + doy
    days_unix = era * 146097 + doe - 719468
    return days_unix - 3657  # 1980-01-06 is day 3657 of the Unix epoch


# --------------------------------------------------------------------------- observation records

@dataclass(frozen=True)
class _Rows:
    epoch: np.ndarray       # (N,) int64 epoch index
    sat_id: np.ndarray      # (N,) S3
    code_rank: np.ndarray   # (N,) int64 rank of the pseudorange code (output order)
    signal: np.ndarray      # (N,) S3
    pr_m: np.ndarray
    cp_cyc: np.ndarray
    doppler_hz: np.ndarray
    cn0_dbhz: np.ndarray
    lli: np.ndarray

    def take(self, idx: np.ndarray) -> "_Rows":
        return _Rows(**{k: getattr(self, k)[idx] for k in self.__dataclass_fields__})

    @staticmethod
    def concatenate(parts: list["_Rows"]) -> "_Rows":
        return _Rows(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in _Rows.__dataclass_fields__})


def _decode_segment(grid: "_LineGrid", hdr: _Header, types: _ObsTypes, walk: _Walk, epochs: np.ndarray,
                    path: Path) -> _Rows:
    """Every satellite record of ``epochs`` (all sharing ``types``) -> candidate rows."""
    v3 = hdr.version >= 3.0
    nsat = walk.epoch_nsat[epochs]
    n_rec = int(nsat.sum())
    epoch_of_rec = np.repeat(epochs, nsat)
    first_in_epoch = np.repeat(np.cumsum(nsat) - nsat, nsat)
    k_in_epoch = np.arange(n_rec) - first_in_epoch
    if v3:
        rec_line = np.repeat(walk.epoch_line[epochs] + 1, nsat) + k_in_epoch
        n_codes = max(len(c) for _, c in types.by_system)
        width = 3 + _FIELD * n_codes
        block = grid.block(rec_line, width)
        sat_b = block[:, :3].copy()
        fields = block[:, 3:]
        lines_per_rec = 1
    else:
        codes = types.codes("*")
        lines_per_rec = -(-len(codes) // 5)
        n_list = np.maximum(0, -(-walk.epoch_nsat // 12) - 1)
        # satellite records start after the epoch line and its satellite-list continuation lines
        first_rec_line = walk.epoch_line[epochs] + 1 + n_list[epochs]
        rec_line = np.repeat(first_rec_line, nsat) + k_in_epoch * lines_per_rec
        all_lines = (rec_line[:, None] + np.arange(lines_per_rec)[None, :]).ravel()
        fields = grid.block(all_lines, 80).reshape(n_rec, 80 * lines_per_rec)
        # satellite ids from the epoch lines, in the same (epoch, record) order
        all_sats = np.frombuffer(walk.sat_ids_v2, dtype=np.uint8).reshape(-1, 3)
        sat_offset = np.concatenate([[0], np.cumsum(walk.epoch_nsat)])
        sat_b = all_sats[np.repeat(sat_offset[epochs], nsat) + k_in_epoch].copy()
    sat_b = _normalise_sat_ids(sat_b, hdr.system, v3, rec_line, path)
    systems = sat_b[:, 0]

    # every pseudorange code of every system, ranked in the output order (sorted code names)
    all_pr_codes = sorted({c for _, cs in types.by_system for c in cs if _is_pseudorange(c, v3)})
    rank_of = {c: r for r, c in enumerate(all_pr_codes)}
    parts = []
    present = set(np.unique(systems).tobytes().decode())
    for system in sorted(present):
        codes = types.codes(system)
        rec = np.flatnonzero(systems == ord(system))
        if codes is None:
            logger.warning("%s: %d records of system %s, which the header gives no observation types for, ignored",
                           path.name, rec.size, system)
            continue
        pr_codes = [c for c in codes if _is_pseudorange(c, v3)]
        if not pr_codes:
            continue
        wanted: list[int] = []  # field indices to decode
        plan = []
        for c in pr_codes:
            signal, (lc, dc, sc) = _companions(c, v3)
            idx = [codes.index(x) if x in codes else -1 for x in (c, lc, dc, sc)]
            if system == "C" and hdr.version < 3.03 and signal[0] == "1":
                # RINEX 3.00-3.02 call BeiDou B1I (1561.098 MHz) band 1 ("C1I"); from 3.03 on it is
                # band 2 ("C2I") and band 1 is B1C at 1575.42 MHz. One name downstream: 3.03's.
                signal = "2" + signal[1:]
            plan.append((c, signal, idx))
            wanted.extend(i for i in idx if i >= 0)
        wanted = sorted(set(wanted))
        col = {f: n for n, f in enumerate(wanted)}
        sub = fields[rec]
        starts = np.asarray(wanted) * _FIELD
        cells = sub[:, starts[:, None] + np.arange(_FIELD)[None, :]]  # (R, F, 16)
        values, bad = _parse_numbers(cells[:, :, :14].reshape(-1, 14))
        values = values.reshape(rec.size, len(wanted))
        bad = bad.reshape(rec.size, len(wanted))
        lli_c = cells[:, :, 14]
        bad_lli = (lli_c != 32) & ((lli_c < 48) | (lli_c > 57))
        if bad.any() or bad_lli.any():
            r, f = np.argwhere(bad | bad_lli)[0]
            line_no = int(rec_line[rec[r]]) + 1 + (0 if v3 else wanted[f] // 5)
            what = "numeric field" if bad[r, f] else "loss-of-lock indicator"
            raise InputError(f"{path}: line {line_no}: garbage in the {what} of observation "
                             f"{codes[wanted[f]]} ({bytes(cells[r, f]).decode('latin-1')!r})")
        lli = np.where(lli_c == 32, 0, lli_c.astype(np.int64) - 48)
        for code, div in ((c, d) for s, c, d in types.scale if s == system):
            if code in codes and codes.index(code) in col:
                values[:, col[codes.index(code)]] /= div
        for code, signal, (ic, il, idd, isn) in plan:
            pr = values[:, col[ic]]
            keep = np.isfinite(pr) & (pr > 0)
            n = int(keep.sum())
            if n == 0:
                continue
            def get(i: int) -> np.ndarray:
                return values[keep, col[i]] if i >= 0 else np.full(n, np.nan)
            r = rec[keep]
            parts.append(_Rows(
                epoch=epoch_of_rec[r], sat_id=sat_b[r].view("S3").ravel(),
                code_rank=np.full(n, rank_of[code], dtype=np.int64),
                signal=np.full(n, signal.encode(), dtype="S3"),
                pr_m=pr[keep], cp_cyc=get(il), doppler_hz=get(idd), cn0_dbhz=get(isn),
                lli=lli[keep, col[il]] if il >= 0 else np.zeros(n, dtype=np.int64)))
    if not parts:
        empty = np.zeros(0)
        return _Rows(np.zeros(0, np.int64), np.zeros(0, "S3"), np.zeros(0, np.int64), np.zeros(0, "S3"),
                     empty, empty, empty, empty, np.zeros(0, np.int64))
    return _Rows.concatenate(parts)


def _is_pseudorange(code: str, v3: bool) -> bool:
    return code.startswith("C") if v3 else code in RINEX2_SIGNALS


def _companions(code: str, v3: bool) -> tuple[str, tuple[str, str, str]]:
    if v3:
        signal = code[1:]
        return signal, (f"L{signal}", f"D{signal}", f"S{signal}")
    signal = RINEX2_SIGNALS[code]
    return signal, _RINEX2_COMPANIONS[signal]


def _normalise_sat_ids(sat_b: np.ndarray, header_system: str, v3: bool, rec_line: np.ndarray,
                       path: Path) -> np.ndarray:
    """(N, 3) satellite-id bytes -> ``"G07"`` form; a blank system letter is the file's system.

    RINEX 2.11 allows a blank letter for GPS; in a single-system file of another system it can only
    mean that system.
    """
    out = sat_b.copy()
    default = header_system if header_system in "GRECJSI" and header_system != " " else "G"
    blank_sys = out[:, 0] == 32
    out[blank_sys, 0] = ord(default)
    out[out[:, 1] == 32, 1] = ord("0")
    ok = np.isin(out[:, 0], np.frombuffer(_SYSTEM_LETTERS, dtype=np.uint8))
    ok &= (out[:, 1] >= 48) & (out[:, 1] <= 57) & (out[:, 2] >= 48) & (out[:, 2] <= 57)
    if not ok.all():
        r = int(np.argmin(ok))
        raise InputError(f"{path}: line {int(rec_line[r]) + 1}: bad satellite id {bytes(sat_b[r]).decode('latin-1')!r}")
    return out


# --------------------------------------------------------------------------- numbers

def _parse_numbers(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fixed-width decimal fields -> (values, bad): shape (M, w) uint8 -> (M,) float64, (M,) bool.

    Blank fields are NaN. A field is bad unless it is blanks around ``[-]digits[.digits]``.
    Fast path: numpy's own bytes -> float64 cast (C, correctly rounded like ``float``) once the
    characters are known to be digits, blanks, '-' and '.' only (so 'nan', 'inf', '1e5' and '1_0'
    cannot slip through); if the cast refuses a field, the strict decoder finds which.
    """
    m, w = c.shape
    if m == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    if w == 14 and m > _CHUNK_FIELDS:  # bound the float64 temporaries of the F14.3 path
        parts = [_parse_numbers(c[k:k + _CHUNK_FIELDS]) for k in range(0, m, _CHUNK_FIELDS)]
        return np.concatenate([v for v, _ in parts]), np.concatenate([b for _, b in parts])
    if w == 14:
        val = _parse_f14_3(c)
        if val is not None:
            return val, np.zeros(m, dtype=bool)
    if _NUMBER_CHAR[c].all():
        blank = (c == 32).all(axis=1)
        text = np.ascontiguousarray(c).view(f"S{w}").ravel().copy()
        text[blank] = b"nan"
        try:
            return text.astype(np.float64), np.zeros(m, dtype=bool)
        except ValueError:
            pass
    return _parse_numbers_strict(c)


def _parse_f14_3(c: np.ndarray) -> np.ndarray | None:
    """RINEX's own F14.3 layout (point in column 11) decoded column by column; None if any field
    departs from it (the general paths take over).

    Works on the 14 character columns as contiguous vectors (numpy reduces slowly along short
    rows). The digits are accumulated Horner-style into an integer below 2**53, exact in
    float64; divided by 1000 it is the double ``float(text)`` gives.
    """
    ct = np.ascontiguousarray(c.T)  # (14, M)
    m = ct.shape[1]
    mant = np.zeros(m)
    bad = np.zeros(m, dtype=bool)
    negative = np.zeros(m, dtype=bool)
    blank = np.ones(m, dtype=bool)
    prev_ns = np.zeros(m, dtype=bool)
    for j in range(14):
        ch = ct[j]
        ns = ch != 32
        digit_value = ch - np.uint8(48)  # wraps below '0', so one comparison tests for a digit
        is_digit = digit_value < 10
        if j < 10:  # blanks, then one run of [-]digits that ends at the point
            minus = ch == 45
            bad |= (prev_ns & ~ns) | (minus & prev_ns) | (ns & ~is_digit & ~minus)
            negative |= minus
            prev_ns = ns
        elif j == 10:
            bad |= ch != 46
        else:
            bad |= ~is_digit
        blank &= ~ns
        if j != 10:
            mant *= 10.0
            mant += np.where(is_digit, digit_value, 0)
    if (bad & ~blank).any():
        return None
    val = mant / 1000.0
    val[negative] *= -1.0
    val[blank] = np.nan
    return val


def _parse_numbers_strict(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_parse_numbers` digit by digit, also telling which fields are malformed.

    The value is the integer of all digits divided by 10**decimals: both exact in float64 for
    up to 15 digits, so the division rounds to the same double as ``float(text)``.
    """
    m, w = c.shape
    if m == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    digit = (c >= 48) & (c <= 57)
    space = c == 32
    minus = c == 45
    dot = c == 46
    ns = ~space
    blank = ~ns.any(axis=1)
    first = np.argmax(ns, axis=1)
    last = w - 1 - np.argmax(ns[:, ::-1], axis=1)
    rows = np.arange(m)
    n_minus = minus.sum(axis=1)
    ok = ((digit | space | minus | dot).all(axis=1)
          & (last - first + 1 == ns.sum(axis=1))
          & ((n_minus == 0) | ((n_minus == 1) & minus[rows, first]))
          & (dot.sum(axis=1) <= 1)
          & digit.any(axis=1))
    bad = ~blank & ~ok
    d = np.where(digit, c - 48, 0).astype(np.int64)
    digits_right = np.cumsum(digit[:, ::-1], axis=1)[:, ::-1] - digit  # digits strictly to the right
    mant = (d * _POW10[np.minimum(digits_right, 18)]).sum(axis=1)
    has_dot = dot.any(axis=1)
    dot_pos = np.where(has_dot, np.argmax(dot, axis=1), w)
    n_dec = (digit & (np.arange(w)[None, :] > dot_pos[:, None])).sum(axis=1)
    val = mant / _POW10[n_dec].astype(np.float64)
    val = np.where(n_minus > 0, -val, val)
    val[blank | bad] = np.nan
    return val, bad


def _raise_bad(bad: np.ndarray, line_index: np.ndarray, path: Path, what: str) -> None:
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(f"{path}: line {int(line_index[k]) + 1}: {what}")


def _ascii_to_str(a: np.ndarray) -> np.ndarray:
    """(N,) ``S3`` -> (N,) ``<U3`` by widening the bytes (numpy's own cast is ~20x slower)."""
    wide = np.zeros((a.size, 3), dtype="<u4")
    wide[:] = a.view(np.uint8).reshape(-1, 3)
    return wide.view("<U3").ravel()


def _text(b: bytes) -> str:
    return b.decode("latin-1")


# --------------------------------------------------------------------------- reference reader

def read_rinex_obs_georinex(path: Path, *, glonass_slots: dict[str, int] | None = None) -> ObservationTable:
    """The former georinex-based reader, kept only as the reference of tests and benchmarks.

    Known differences to :func:`read_rinex_obs`: georinex reports loss-of-lock indicators only for
    bands 1 and 2 (RINEX 3) or ``L1``/``L2``/``L5`` (RINEX 2), so other bands read LLI 0 here;
    it ignores epoch flags in RINEX 3 (event records would be read as satellites) and stops
    silently at the first line it cannot parse.
    """
    import georinex

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = georinex.load(path, useindicators=True)
    except Exception as err:  # georinex raises bare ValueError/IndexError/KeyError on bad text
        raise InputError(f"{path}: not a readable RINEX observation file ({type(err).__name__}: {err})") from None
    if ds is None or ds.attrs.get("rinextype") != "obs":
        raise InputError(f"{path}: not a RINEX observation file")
    if ds.sizes.get("time", 0) == 0 or ds.sizes.get("sv", 0) == 0:
        raise InputError(f"{path}: RINEX file holds no observation epochs")
    time_system = str(ds.attrs.get("time_system", "GPS")).strip() or "GPS"
    if time_system not in _SUPPORTED_TIME_SYSTEMS:
        raise InputError(f"{path}: time system {time_system!r} is not supported (GPS time expected)")

    t_unix_ns = ds["time"].values.astype("datetime64[ns]").astype(np.int64)
    epoch_t = _exact_epoch_times(path, (t_unix_ns - int(GPS_UNIX_OFFSET_S) * 1_000_000_000) / 1e9)
    if time_system == "BDT":
        epoch_t = epoch_t + _BDT_TO_GPST_S
    sv = ds["sv"].values.astype("<U3")
    is_v2 = float(ds.attrs.get("version", 3.0)) < 3.0

    per_signal = []  # (signal, pr, cp, dop, cn0, lli) arrays of shape (T, S)
    names = set(ds.data_vars)
    for code in sorted(names):
        if is_v2:
            if code not in RINEX2_SIGNALS:
                continue
            signal = RINEX2_SIGNALS[code]
            lcode, dcode, scode = _RINEX2_COMPANIONS[signal]
        else:
            m = re.fullmatch(r"C(\d[A-Z])", code)
            if m is None:
                continue
            signal = m.group(1)
            lcode, dcode, scode = f"L{signal}", f"D{signal}", f"S{signal}"
        pr = ds[code].values
        shape = pr.shape

        def get(name: str) -> np.ndarray:
            return ds[name].values if name in names else np.full(shape, np.nan)
        lli = get(f"{lcode}lli")
        per_signal.append((signal, pr, get(lcode), get(dcode), get(scode), np.nan_to_num(lli, nan=0.0)))
    if not per_signal:
        raise InputError(f"{path}: no pseudorange observation types found")

    n_t, n_s = len(epoch_t), len(sv)
    n_g = len(per_signal)
    pr = np.stack([p[1] for p in per_signal], axis=-1)
    cp = np.stack([p[2] for p in per_signal], axis=-1)
    dop = np.stack([p[3] for p in per_signal], axis=-1)
    cn0 = np.stack([p[4] for p in per_signal], axis=-1)
    lli = np.stack([p[5] for p in per_signal], axis=-1)
    sig = np.broadcast_to(np.array([p[0] for p in per_signal], dtype="<U3"), (n_t, n_s, n_g))
    sat = np.broadcast_to(sv[None, :, None], (n_t, n_s, n_g))
    valid = np.isfinite(pr) & (pr > 0)
    counts = valid.reshape(n_t, -1).sum(axis=1)
    keep_epoch = counts > 0
    if not keep_epoch.any():
        raise InputError(f"{path}: no valid pseudoranges")
    start = np.concatenate([[0], np.cumsum(counts[keep_epoch])]).astype(np.int64)
    sat_flat = sat[valid]
    sig_flat = sig[valid]
    slots = None
    if glonass_slots:
        slots = np.array([glonass_slots.get(s, np.nan) if s.startswith("R") else 0 for s in sat_flat], dtype=float)
    freq = carrier_frequency_hz(sat_flat, sig_flat, slots)
    n = int(valid.sum())
    nan = np.full(n, np.nan)
    return ObservationTable(
        epoch_t_gps_s=epoch_t[keep_epoch].astype(np.float64),
        epoch_start=start,
        sat_id=sat_flat.astype("<U3"),
        signal=sig_flat.astype("<U3"),
        freq_hz=freq,
        pr_m=pr[valid].astype(np.float64),
        cp_cyc=cp[valid].astype(np.float64),
        doppler_hz=dop[valid].astype(np.float64),
        cn0_dbhz=cn0[valid].astype(np.float64),
        pr_std_m=nan.copy(),
        cp_std_cyc=nan.copy(),
        doppler_std_hz=nan.copy(),
        lock_s=nan.copy(),
        lli=lli[valid].astype(np.int32),
    )


# georinex truncates epoch times to whole milliseconds; the reference reader restores them.
_EPOCH_V2 = re.compile(rb"^ (\d\d) ([ \d]\d) ([ \d]\d) ([ \d]\d) ([ \d]\d) ?([ \d]\d\.\d{7})  [01]", re.M)
_EPOCH_V3 = re.compile(rb"^> (\d{4}) (\d\d) (\d\d) (\d\d) (\d\d) ?([ \d]\d\.\d{7})  [01]", re.M)


def _exact_epoch_times(path: Path, t_georinex_gps_s: np.ndarray) -> np.ndarray:
    """Replace georinex's epoch times (truncated to whole milliseconds) with the epoch lines'
    own seconds (0.1 µs resolution), matched within that millisecond.

    A 5 Hz receiver reports epochs such as 42.3999998 s: truncated to 42.399 s the satellites
    would be placed 1 ms early (up to ~1.6 m of position error at 800 m/s range rate).
    """
    try:
        text = read_bytes(path)
    except InputError:
        return t_georinex_gps_s
    rows = _EPOCH_V3.findall(text) or _EPOCH_V2.findall(text)
    if not rows:
        return t_georinex_gps_s
    a = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
    year = a[:, 0].astype(int)
    year = np.where(year < 80, year + 2000, np.where(year < 100, year + 1900, year))
    days = (np.array([f"{y:04d}-{int(m):02d}-{int(d):02d}" for y, m, d in zip(year, a[:, 1], a[:, 2])],
                     dtype="datetime64[D]") - np.datetime64("1980-01-06", "D")).astype(np.int64)
    t_exact = np.unique(days * 86400.0 + a[:, 3] * 3600.0 + a[:, 4] * 60.0 + a[:, 5])
    idx = np.clip(np.searchsorted(t_exact, t_georinex_gps_s - 1e-6), 0, len(t_exact) - 1)
    d = t_exact[idx] - t_georinex_gps_s
    match = (d > -1e-6) & (d < 1e-3 + 1e-6)
    return np.where(match, t_exact[idx], t_georinex_gps_s)
