"""RINEX 2, 3 and 4 navigation files -> broadcast ephemeris records.

A reader of the fixed-width text itself (RINEX 2.10/2.11 GPS ``.n``, GLONASS ``.g`` and
Galileo ``.l`` files; RINEX 3.02–3.05 single-system and mixed files; RINEX 4.00 files with
``> EPH``/``> STO``/``> EOP``/``> ION`` records). It replaces georinex, which refuses records
whose trailing fields are blank (RINEX allows them; the Leica Spider BeiDou files of the Hong
Kong SatRef network end every record so) and needs ~1 s per file. RTKLIB's reader (pyrtklib)
reads them but is a benchmark-only C dependency that hands back C structs; the tests check this
reader against both (georinex on the Berlin files, RTKLIB on the Hong Kong files).

Parsing follows the RINEX text rules:

- numbers are 19-character fields (after 4 leading spaces in RINEX 3/4 continuation lines, 3 in
  RINEX 2; the first line's 3 fields follow the epoch), Fortran ``D`` exponents, and may touch
  each other (``-1.234D-09-5.678D-01``): the columns, not the spaces, delimit them;
- a blank field (spare fields, or values missing at the end of a line or of the record) is
  "not given": orbit and clock fields are required, the rest fall back as RTKLIB does (group
  delay and health 0, issue of data −1, accuracy NaN, fit interval 4 h, week from toc);
- a record that cannot be used (a non-number in a field, a missing orbit or clock value, an
  impossible orbit, a lost or repeated line inside it, a cut-off record at the end of a
  truncated file — also one cut inside its last number) is skipped, and one warning per file
  gives the count; a file with no usable record is refused.

Vendor conventions are converted once, here:

- every reference time becomes GPS seconds since 1980-01-06: GPS/QZSS/Galileo toc from the
  record epoch (GST is steered to GPST, the RINEX Galileo week is GPS-aligned), BeiDou
  BDT = GPST − 14 s with BDT week 0 = GPS week 1356, GLONASS tb from UTC by adding the
  leap seconds (header ``LEAP SECONDS`` or :func:`gnss_io.types.gps_minus_utc_s`);
- toe is built from the record's week and toe-of-week and moved by whole weeks to lie within
  half a week of toc (a record broadcast across a week boundary has its week number tied to
  toe in some writers and to toc in others);
- GLONASS positions, velocities and accelerations are metres (RINEX writes km);
  the clock is kept as RINEX writes it, −τn and +γn;
- the single-frequency group delay: GPS/QZSS TGD, BeiDou TGD1 (B1I), Galileo BGD(E1,E5b) for
  I/NAV records and BGD(E1,E5a) for F/NAV records (each matches its own clock polynomial, so
  both give the E1 clock).

Skipped with a debug count (no model downstream): SBAS and IRNSS records, and in RINEX 4 the
CNAV/CNV1/CNV2/CNV3 messages and the STO/EOP records and ionosphere records other than GPS
Klobuchar. GPS Klobuchar parameters come from RINEX 2 ``ION ALPHA``/``ION BETA``, RINEX 3
``IONOSPHERIC CORR`` ``GPSA``/``GPSB`` headers or RINEX 4 ``> ION G.. LNAV`` records.
"""

from __future__ import annotations

import collections
import datetime as dt
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from plumbing.errors import InputError
from gnss_io.readers.compression import read_bytes
from gnss_io.types import (
    SECONDS_PER_WEEK,
    Ephemeris,
    GlonassEphemeris,
    KeplerEphemeris,
    KlobucharParams,
    gps_minus_utc_s,
)

__all__ = ["read_rinex_nav"]

logger = logging.getLogger(__name__)

_GPS_EPOCH = np.datetime64("1980-01-06T00:00:00", "ns")
_GPS_EPOCH_DT = dt.datetime(1980, 1, 6)
_BDT_OFFSET_S = 14.0
_BDT_WEEK0 = 1356

_FIELD = 19          # characters per number
_KEPLER = ("G", "J", "E", "C")
_N_KEPLER_FIELDS = 29   # 3 on the epoch line + 7 lines of 4 - the last line's 2 spares
_N_GLONASS_FIELDS = 15  # 3 + 3 lines of 4 (the 4th line of RINEX 3.05/4 is not needed)
# Field index of each KeplerEphemeris value in the record (RINEX 3 Table A4/A8/A14 order).
_KEPLER_FIELDS = {
    "af0_s": 0, "af1_sps": 1, "af2_sps2": 2, "crs_m": 4, "delta_n_radps": 5, "m0_rad": 6,
    "cuc_rad": 7, "e": 8, "cus_rad": 9, "sqrt_a_sqrtm": 10, "cic_rad": 12, "omega0_rad": 13,
    "cis_rad": 14, "i0_rad": 15, "crc_m": 16, "omega_rad": 17, "omega_dot_radps": 18,
    "idot_radps": 19,
}
_K_IODE, _K_TOE, _K_DATASRC, _K_WEEK, _K_URA, _K_HEALTH, _K_TGD, _K_TGD2, _K_FIT = 3, 11, 20, 21, 23, 24, 25, 26, 28
# GLONASS: −τn, +γn, tk; X, Ẋ, Ẍ, health; Y, Ẏ, Ÿ, slot; Z, Ż, Z̈, age (km, km/s, km/s²).
_R_POS, _R_VEL, _R_ACC, _R_HEALTH, _R_SLOT = (3, 7, 11), (4, 8, 12), (5, 9, 13), 6, 10
# Lines per record (epoch line included); GLONASS has a 5th line from RINEX 3.05 on.
_LINES = {"G": 8, "J": 8, "E": 8, "C": 8, "I": 8, "R": 4, "S": 4}
_MAX_LINES = {**_LINES, "R": 5}
# RINEX 4 messages read; the others (CNAV, CNV1-3, SBAS, IRNSS) are skipped with a count.
_V4_MESSAGES = {"G": ("LNAV",), "J": ("LNAV",), "E": ("INAV", "FNAV"), "C": ("D1", "D2"), "R": ("FDMA",)}
# RINEX 2 file type letter (column 21) -> system of its records.
_V2_SYSTEM = {"N": "G", "G": "R", "E": "E", "L": "E", "J": "J", "H": "S", "C": "C"}
_V3_RECORD_START = re.compile(r"[GRECJSI][ \d]\d [ \d]{3}\d ")
# Plausibility bounds: catch records that a truncated or damaged file left zero-filled.
_SQRT_A_RANGE = (4000.0, 7500.0)   # √m: GPS 5153, Galileo 5440, BDS MEO 5282, GEO/IGSO/QZSS 6493
_GLONASS_RADIUS_M = (24.0e6, 27.0e6)  # GLONASS orbit radius 25.5e6 m, e < 0.01


def read_rinex_nav(paths: Sequence[Path] | Path, *, accept_truncated: bool = False
                   ) -> tuple[tuple[Ephemeris, ...], KlobucharParams | None]:
    """Read broadcast ephemerides from RINEX 2 (``.n``, ``.g``, ``.l``), 3 or 4 navigation files.

    Parameters
    ----------
    paths : navigation files, plain or compressed (gzip, ``.Z``, bzip2, zip); records of all
        files are merged and copies of the same broadcast (also when two tools wrote it with
        different digits) are kept once, the first read.
    accept_truncated : a file that ends inside a record (cut short) is an error by default, as
        for every other input; with this its complete records are kept, with one warning.

    Returns
    -------
    records : :class:`KeplerEphemeris` (GPS, QZSS, Galileo, BeiDou) and
        :class:`GlonassEphemeris`, sorted by satellite and toe.
    iono : GPS Klobuchar parameters from the first file that has them, else None.

    Raises
    ------
    InputError
        A file is missing, not a navigation file, or holds no usable GPS/GLONASS/Galileo/
        BeiDou/QZSS record, or ends inside a record (unless ``accept_truncated``). Damaged
        records among usable ones are skipped with one warning per file instead.
    """
    if isinstance(paths, (str, Path)):
        paths = [Path(paths)]
    records: dict[tuple, Ephemeris] = {}
    iono: KlobucharParams | None = None
    for path in paths:
        path = Path(path)
        nav = _parse_file(path, accept_truncated)
        for rec in nav.records:
            records.setdefault(_dedup_key(rec), rec)
        if iono is None:
            iono = nav.iono
    out = sorted(records.values(), key=lambda r: (r.sat_id, r.toe_gps_s))
    return tuple(out), iono


# --------------------------------------------------------------------------- file, header

@dataclass(frozen=True)
class _Header:
    version: float
    system: str              # "M" for mixed files, else the system of every record
    leap_s: int | None       # GPS − UTC from LEAP SECONDS
    iono: KlobucharParams | None
    body_start: int          # index of the first line after END OF HEADER


@dataclass(frozen=True)
class _FileNav:
    records: list[Ephemeris]
    iono: KlobucharParams | None


def _parse_file(path: Path, accept_truncated: bool = False) -> _FileNav:
    # Decompression (gzip/.Z/bzip2/zip) is helper A's shared reader; it raises the
    # InputError for a missing or empty file.
    data = read_bytes(path)
    # A damaged byte only spoils its own record: the replacement character fails that number.
    lines = data.decode("ascii", errors="replace").splitlines()
    header = _parse_header(lines, path)
    v4 = header.version >= 4.0
    blocks, n_orphans = _blocks(lines[header.body_start:], header)
    cut_short = bool(blocks) and _ends_inside_a_number(data)
    if cut_short:
        blocks.pop()  # a truncated file: its cut record is damaged even if its orbit lines are whole
        n_orphans += 1
    kepler_rows: list[tuple[str, float, str, list[float]]] = []
    glonass_rows: list[tuple[str, float, list[float]]] = []
    skipped: collections.Counter = collections.Counter()
    n_damaged = n_orphans
    iono = header.iono
    for i_block, (kind, block) in enumerate(blocks):
        extra = _extra_lines(kind, block, header) if block else ""
        if extra == "glued":
            n_damaged += 1  # the glued record; this one is still read from its own lines
        parsed = None if extra == "inside" else _parse_block(kind, block, header)
        if parsed is None:
            n_damaged += 1
            # A last record with lines missing is what a file cut between two lines looks like.
            cut_short = cut_short or (i_block == len(blocks) - 1 and _short_block(kind, block, header))
            continue
        what, sat, t_s, message, values = parsed
        if what == "skip":
            skipped[message] += 1
        elif what == "ion":
            if iono is None:
                iono = _klobuchar_values(values[:8])
        elif sat[0] == "R":
            glonass_rows.append((sat, t_s, values))
        else:
            kepler_rows.append((sat, t_s, message, values))
    kepler, bad_k = _kepler_records(kepler_rows, v4)
    glonass, bad_r = _glonass_records(glonass_rows, header, path)
    file_records: list[Ephemeris] = [*kepler, *glonass]
    n_bad = n_damaged + bad_k + bad_r
    n_total = len(kepler_rows) + len(glonass_rows) + n_damaged
    if skipped:
        logger.debug("%s: skipped (no model downstream): %s", path,
                     ", ".join(f"{n} {k}" for k, n in sorted(skipped.items())))
    if not file_records:
        if n_bad:
            raise InputError(f"{path}: no usable navigation record, {n_bad} of {n_total} damaged (missing "
                             "or unreadable orbit/clock values, or an impossible orbit); truncated or damaged file?")
        raise InputError(f"{path}: no GPS/GLONASS/Galileo/BeiDou/QZSS ephemeris records")
    if cut_short and not accept_truncated:
        raise InputError(f"{path}: the file ends inside a record (cut short?) after {len(file_records)} "
                         "complete records; pass --accept-truncated to use them")
    if n_bad:
        # One line that says how much was kept: the complete records are each a valid broadcast,
        # so a damaged or cut file still serves the satellites they cover (issue 10).
        logger.warning("%s: %d of %d records skipped (damaged%s), %d kept", path, n_bad, n_total,
                       "; the file ends inside a record: cut short?" if cut_short else "", len(file_records))
    logger.debug("%s: %d records", path, len(file_records))
    return _FileNav(file_records, iono)


_COMPLETE_NUMBER_END = re.compile(rb"\d[DEde][+-]\d\d\s*$")


def _ends_inside_a_number(data: bytes) -> bool:
    """The file stops without a line end after a number cut short (``0.86`` of
    ``0.864000000000D+05``): RINEX numbers end in a two-digit exponent."""
    if not data or data[-1:] in (b"\n", b"\r"):
        return False
    last = data[data.rfind(b"\n") + 1:]
    return bool(last.strip()) and _COMPLETE_NUMBER_END.search(last) is None


def _parse_header(lines: list[str], path: Path) -> _Header:
    if not lines or "RINEX VERSION / TYPE" not in lines[0][60:]:
        raise InputError(f"{path}: not a RINEX file (no 'RINEX VERSION / TYPE' first line)")
    first = lines[0]
    try:
        version = float(first[:9])
    except ValueError:
        raise InputError(f"{path}: unreadable RINEX version {first[:9].strip()!r}") from None
    kind = first[20:21]
    if version >= 3.0:
        if kind != "N":
            raise InputError(f"{path}: not a RINEX navigation file (type {kind!r})")
        system = first[40:41].upper() or "M"
        system = "M" if system == " " else system
    else:
        if kind not in _V2_SYSTEM:
            raise InputError(f"{path}: not a RINEX navigation file (type {kind!r})")
        system = _V2_SYSTEM[kind]
    leap: int | None = None
    ion: dict[str, list[float]] = {}
    end = None
    for i, line in enumerate(lines[1:], start=1):
        label = line[60:80].strip()
        if label == "END OF HEADER":
            end = i + 1
            break
        if label == "LEAP SECONDS":
            leap = _leap_seconds(line)
        elif label in ("ION ALPHA", "ION BETA"):  # RINEX 2: 2X,4D12.4
            ion["A" if label == "ION ALPHA" else "B"] = _numbers(line, 2, 12, 4)
        elif label == "IONOSPHERIC CORR" and line[:4] in ("GPSA", "GPSB"):  # RINEX 3: A4,1X,4D12.4
            ion[line[3]] = _numbers(line, 5, 12, 4)
    if end is None:
        raise InputError(f"{path}: RINEX header without 'END OF HEADER'")
    iono = _klobuchar_values(ion.get("A", []) + ion.get("B", [])) if len(ion) == 2 else None
    return _Header(version, system, leap, iono, end)


def _leap_seconds(line: str) -> int | None:
    """GPS − UTC from a LEAP SECONDS line (RINEX 3.04+ may state it in BDT: BDT − UTC)."""
    try:
        leap = int(line[:6])
    except ValueError:
        return None
    return leap + int(_BDT_OFFSET_S) if line[24:27] == "BDS" else leap


def _numbers(line: str, start: int, width: int, n: int) -> list[float]:
    """``n`` fixed-width numbers from ``start``; a blank or unreadable one is NaN."""
    out = []
    for j in range(n):
        text = line[start + j * width:start + (j + 1) * width].strip()
        try:
            out.append(float(text.replace("D", "E").replace("d", "e")) if text else math.nan)
        except ValueError:
            out.append(math.nan)
    return out


def _klobuchar_values(c: list[float]) -> KlobucharParams | None:
    if len(c) != 8 or not all(math.isfinite(x) for x in c):
        return None
    return KlobucharParams(alpha=tuple(c[:4]), beta=tuple(c[4:]))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- records

def _blocks(body: list[str], header: _Header) -> tuple[list[tuple[str, list[str]]], int]:
    """Split the body into records: (kind, lines), kind = the RINEX 4 ``> ...`` line or "".

    Returns the records and the number of stray non-blank lines found before the first one
    (each such run counts as one damaged record).
    """
    v4 = header.version >= 4.0
    if v4:
        def starts(line: str) -> bool:
            return line[:1] == ">"
    elif header.version >= 3.0:
        def starts(line: str) -> bool:
            return _V3_RECORD_START.match(line) is not None
    else:
        def starts(line: str) -> bool:
            return line[:2].strip().isdigit() and line[2:3] == " "
    blocks: list[tuple[str, list[str]]] = []
    stray = 0
    current: list[str] | None = None
    for line in body:
        if starts(line):
            if v4:
                blocks.append((line[1:].strip() or "?", []))  # "?": a "> " line without a type
            else:
                blocks.append(("", [line]))
            current = blocks[-1][1]
        elif current is not None:
            current.append(line)
        elif line.strip():
            stray = 1
    return blocks, stray


def _parse_block(kind: str, block: list[str], header: _Header):
    """One record -> ("eph"|"ion"|"skip", sat, epoch GPS s (system time), message, fields).

    None when the record is damaged: an unreadable epoch or number, a continuation line that
    is not one, or (for records we read) a missing line. Lines beyond the record's last one
    are judged by :func:`_extra_lines`.
    """
    while block and not block[-1].strip():
        block = block[:-1]  # trailing blank lines separate records in some files
    v2 = header.version < 3.0
    if kind:  # RINEX 4: "> EPH G01 LNAV", "> ION G01 LNAV", "> STO C20 CNVX", ...
        tokens = kind.split()
        if len(tokens) < 2 or not block:
            return None
        rtype, sat, message = tokens[0], tokens[1][:3], (tokens[2] if len(tokens) > 2 else "")
        if rtype == "ION":
            if sat[:1] != "G" or message != "LNAV":
                return ("skip", sat, 0.0, f"ION {sat[:1]} {message}", [])
            values = _fields(block, 23, 4, 9, len(block))
            return None if values is None else ("ion", sat, 0.0, message, values)
        if rtype != "EPH":
            return ("skip", sat, 0.0, rtype, [])
        if message not in _V4_MESSAGES.get(sat[:1], ()):
            return ("skip", sat, 0.0, f"{sat[:1]} {message or '?'}", [])
        if block[0][:3].replace(" ", "0") != sat:
            return None
    if v2:
        system = header.system
        try:
            sat = f"{system}{int(block[0][:2]):02d}"
        except ValueError:
            return None
        epoch_end, first_col, cont_col = 22, 22, 3
    else:
        sat = block[0][:3].replace(" ", "0")
        system = sat[0]
        epoch_end, first_col, cont_col = 23, 23, 4
    if system in ("S", "I"):
        return ("skip", sat, 0.0, system, [])
    t_s = _epoch_gps_s(block[0][3 if v2 else 4:epoch_end], v2)
    if t_s is None:
        return None
    n_lines = _LINES[system]
    # Fewer lines: a record cut off, or a line lost inside it (the values after it would be
    # read into the wrong fields). A Keplerian record may lack its whole last line
    # (transmission time, fit interval: not needed) — then its 7th line is the accuracy,
    # health, group delay line, whose 3rd/4th fields are given; were a line lost earlier, the
    # 7th line would be the last one, whose 3rd/4th fields are spares, blank.
    if len(block) < n_lines and not (
            system != "R" and len(block) == n_lines - 1 and block[-1][cont_col + 2 * _FIELD:].strip()):
        return None
    n_fields = _N_GLONASS_FIELDS if system == "R" else _N_KEPLER_FIELDS
    values = _fields(block, first_col, cont_col, n_fields, min(len(block), n_lines))
    if values is None:
        return None
    return ("eph", sat, t_s, kind.split()[2] if kind else "", values)


def _short_block(kind: str, block: list[str], header: _Header) -> bool:
    """The record has fewer lines than its system's records (ION/STO/EOP records: never)."""
    if not block:
        return True
    if kind:
        tokens = kind.split()
        if tokens[0] != "EPH" or len(tokens) < 2:
            return False
        system = tokens[1][:1]
    else:
        system = header.system if header.version < 3.0 else block[0][:1]
    return system in _LINES and len(block) < _LINES[system]


def _extra_lines(kind: str, block: list[str], header: _Header) -> str:
    """Lines after the record's last one (RINEX 3.05 and 4 GLONASS records have a 5th line).

    "" if none; "glued" if the first extra line is not a continuation line: a following record
    whose epoch line is damaged was glued to this one, whose own lines are intact; "inside" if
    it is one: a line was repeated or inserted inside this record, whose fields would shift.
    """
    if kind:
        tokens = kind.split()
        if tokens[0] != "EPH" or len(tokens) < 3 or tokens[2] not in _V4_MESSAGES.get(tokens[1][:1], ()):
            return ""  # STO/EOP/ION records and messages we skip (CNAV has 9 lines, CNV2 10)
        system = tokens[1][:1]
    else:
        system = header.system if header.version < 3.0 else block[0][:1]
    n_max = _MAX_LINES.get(system)
    if n_max is None:
        return ""
    if system == "R" and header.version < 3.05:
        n_max = _LINES["R"]  # the 5th GLONASS line exists from RINEX 3.05 on
    extra = [line for line in block[n_max:] if line.strip()]
    if not extra:
        return ""
    cont_col = 3 if header.version < 3.0 else 4
    return "inside" if not extra[0][:cont_col].strip() else "glued"


def _fields(block: list[str], first_col: int, cont_col: int, n_fields: int, n_lines: int) -> list[float] | None:
    """Numbers of a record: 3 after the epoch, then 4 per continuation line; blank -> NaN.

    None if a field holds something that is not a number or a continuation line does not
    start with blanks (a damaged record).
    """
    values: list[float] = []
    for k in range(n_lines):
        line = block[k]
        if k == 0:
            start, n = first_col, 3
        else:
            if line[:cont_col].strip():
                return None
            start, n = cont_col, 4
        line = line.replace("D", "E").replace("d", "e")  # Fortran exponents, once per line
        for a in range(start, start + n * _FIELD, _FIELD):
            text = line[a:a + _FIELD]
            try:
                values.append(float(text))  # float() ignores the padding blanks itself
            except ValueError:
                if text.strip():
                    return None
                values.append(math.nan)  # blank (or past the end of a cut line)
    values = values[:n_fields]
    values += [math.nan] * (n_fields - len(values))
    return values


def _epoch_gps_s(text: str, v2: bool) -> float | None:
    """``yyyy mm dd hh mm ss`` (RINEX 3/4) or ``yy mm dd hh mm ss.s`` (RINEX 2) -> seconds
    since the GPS epoch in the record's own time scale; None if unreadable."""
    parts = text.split()
    if len(parts) != 6:
        return None
    try:
        year, month, day, hour, minute = (int(p) for p in parts[:5])
        second = float(parts[5])
        if v2:
            year += 2000 if year < 80 else 1900
        days = (dt.date(year, month, day) - _GPS_EPOCH_DT.date()).days
    except ValueError:
        return None
    if not (0 <= hour < 24 and 0 <= minute < 60 and 0.0 <= second < 61.0):
        return None
    return float(days * 86400 + hour * 3600 + minute * 60) + second


# --------------------------------------------------------------------------- Keplerian systems

def _kepler_records(rows: list[tuple[str, float, str, list[float]]], v4: bool) -> tuple[list[KeplerEphemeris], int]:
    """Records of G/J/E/C rows and the number of rows skipped as damaged."""
    if not rows:
        return [], 0
    sat = np.array([r[0] for r in rows], dtype="<U3")
    epoch = np.array([r[1] for r in rows], dtype=np.float64)
    message = np.array([r[2] for r in rows])
    v = np.array([r[3] for r in rows], dtype=np.float64)  # (N, 29)
    system = sat.astype("<U1")
    is_c, is_e = system == "C", system == "E"
    col = {f: v[:, i] for f, i in _KEPLER_FIELDS.items()}
    toe_sow = v[:, _K_TOE]

    required = np.stack([*col.values(), toe_sow], axis=1)
    sqrt_a, ecc = col["sqrt_a_sqrtm"], col["e"]
    with np.errstate(invalid="ignore"):
        good = (np.all(np.isfinite(required), axis=1)
                & (sqrt_a >= _SQRT_A_RANGE[0]) & (sqrt_a <= _SQRT_A_RANGE[1]) & (ecc >= 0) & (ecc < 0.5)
                & (toe_sow >= 0) & (toe_sow <= SECONDS_PER_WEEK)
                # integer fields beyond 32 bits are a damaged number, not a value
                & ~(np.abs(v[:, _K_IODE]) >= 2.0**31) & ~(np.abs(v[:, _K_HEALTH]) >= 2.0**31))
    n_bad = int((~good).sum())
    sat, epoch, message, v, system, is_c, is_e = (a[good] for a in (sat, epoch, message, v, system, is_c, is_e))
    col = {f: c[good] for f, c in col.items()}
    toe_sow = toe_sow[good]

    src = v[:, _K_DATASRC]
    # F/NAV: data source bit 8 (RINEX 3); RINEX 4 also names the message.
    fnav = is_e & np.where(np.isfinite(src), (np.nan_to_num(src).astype(np.int64) & 0x100) != 0,
                           message == "FNAV")
    tgd = np.where(is_e & ~fnav, v[:, _K_TGD2], v[:, _K_TGD])
    tgd = np.where(np.isfinite(tgd), tgd, 0.0)     # not given: no group delay (as RTKLIB)
    health = np.where(np.isfinite(v[:, _K_HEALTH]), v[:, _K_HEALTH], 0.0)

    offset = np.where(is_c, _BDT_OFFSET_S, 0.0)
    toc = epoch + offset
    week = np.where(is_c, v[:, _K_WEEK] + _BDT_WEEK0, v[:, _K_WEEK])
    week = np.where(np.isfinite(week), week, np.floor(toc / SECONDS_PER_WEEK))
    toe = week * SECONDS_PER_WEEK + toe_sow + offset
    toe = toe + np.rint((toc - toe) / SECONDS_PER_WEEK) * SECONDS_PER_WEEK  # week rollover toc vs toe

    iode = v[:, _K_IODE]
    ura = v[:, _K_URA]
    fit_raw = v[:, _K_FIT]
    fit_h = np.select(
        [system == "G", system == "J"],
        # GPS: hours (0 or blank = unknown -> 4 h); QZSS: flag, 0 = 2 h, 1 = longer (take 4 h).
        [np.where(np.isfinite(fit_raw) & (fit_raw >= 4), fit_raw, 4.0), np.where(fit_raw == 1, 4.0, 2.0)],
        4.0,
    )

    lists = {f: c.tolist() for f, c in col.items()}
    toc_l, toe_l, tgd_l, ura_l, fit_l = toc.tolist(), toe.tolist(), tgd.tolist(), ura.tolist(), (fit_h * 3600.0).tolist()
    iode_l = np.where(np.isfinite(iode), iode, -1).astype(np.int64).tolist()
    health_l = health.astype(np.int64).tolist()
    sat_l = sat.tolist()
    records = [
        KeplerEphemeris(
            sat_id=sat_l[i], toc_gps_s=toc_l[i], toe_gps_s=toe_l[i], tgd_s=tgd_l[i],
            iode=iode_l[i], health=health_l[i], ura_m=ura_l[i], fit_interval_s=fit_l[i],
            **{f: lists[f][i] for f in _KEPLER_FIELDS},
        )
        for i in range(len(sat_l))
    ]
    return records, n_bad


# --------------------------------------------------------------------------- GLONASS

def _glonass_records(rows: list[tuple[str, float, list[float]]], header: _Header, path: Path) -> tuple[list[GlonassEphemeris], int]:
    """Records of GLONASS rows and the number of rows skipped as damaged."""
    if not rows:
        return [], 0
    sat = np.array([r[0] for r in rows], dtype="<U3")
    epoch_utc = np.array([r[1] for r in rows], dtype=np.float64)
    v = np.array([r[2] for r in rows], dtype=np.float64)  # (N, 15)
    p = v[:, _R_POS] * 1e3
    vel = v[:, _R_VEL] * 1e3
    acc = v[:, _R_ACC] * 1e3
    clock = v[:, :2]
    slot = v[:, _R_SLOT]
    required = np.concatenate([p, vel, acc, clock, slot[:, None]], axis=1)
    radius = np.linalg.norm(p, axis=1)
    with np.errstate(invalid="ignore"):
        good = (np.all(np.isfinite(required), axis=1)
                & (radius >= _GLONASS_RADIUS_M[0]) & (radius <= _GLONASS_RADIUS_M[1])
                & (slot >= -7) & (slot <= 24) & ~(np.abs(v[:, _R_HEALTH]) >= 2.0**31))
    n_bad = int((~good).sum())
    sat, epoch_utc, v, p, vel, acc, slot = (a[good] for a in (sat, epoch_utc, v, p, vel, acc, slot))
    health = np.where(np.isfinite(v[:, _R_HEALTH]), v[:, _R_HEALTH], 0.0)

    if header.leap_s is not None:
        leap_s = np.full(sat.size, float(header.leap_s))
    else:
        utc = _GPS_EPOCH + (epoch_utc * 1e9).astype("timedelta64[ns]")
        leap_s = gps_minus_utc_s(utc).astype(np.float64)
    toe = epoch_utc + leap_s  # RINEX GLONASS epochs are UTC (tb)

    toe_l, p_l, vel_l, acc_l = toe.tolist(), p.tolist(), vel.tolist(), acc.tolist()
    bias_l, rel_l = v[:, 0].tolist(), v[:, 1].tolist()
    slot_l, health_l, sat_l = slot.astype(np.int64).tolist(), health.astype(np.int64).tolist(), sat.tolist()
    records = [
        GlonassEphemeris(
            sat_id=sat_l[i], toe_gps_s=toe_l[i], p_ecef_m=tuple(p_l[i]), v_ecef_mps=tuple(vel_l[i]),
            a_ecef_mps2=tuple(acc_l[i]), clk_bias_s=bias_l[i], clk_rel_freq=rel_l[i],
            freq_slot=slot_l[i], health=health_l[i],
        )
        for i in range(len(sat_l))
    ]
    return records, n_bad


# --------------------------------------------------------------------------- dedup

def _dedup_key(rec: Ephemeris) -> tuple:
    """Identity of a broadcast: the same record written by two tools differs in the 12th digit.

    Kepler: satellite, toe, toc, issue of data, health, af0 and group delay (af0/TGD to 1e-12 s,
    far below their 5e-11 s broadcast resolution but above the 1e-16 s formatting noise; af0 and
    TGD also separate Galileo I/NAV from F/NAV). GLONASS: satellite, tb, health, slot, −τn and
    the position to 1 m (format noise is 1e-5 m).
    """
    if isinstance(rec, KeplerEphemeris):
        return ("K", rec.sat_id, rec.toe_gps_s, rec.toc_gps_s, rec.iode, rec.health,
                round(rec.af0_s * 1e12), round(rec.tgd_s * 1e12))
    return ("R", rec.sat_id, rec.toe_gps_s, rec.health, rec.freq_slot, round(rec.clk_bias_s * 1e12),
            tuple(round(x) for x in rec.p_ecef_m))
