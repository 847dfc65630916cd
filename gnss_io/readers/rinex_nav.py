"""RINEX 2 / 3 navigation files -> broadcast ephemeris records (via georinex).

Vendor conventions are converted once, here:

- every reference time becomes GPS seconds since 1980-01-06: GPS/QZSS/Galileo toc from the
  record epoch (GST is steered to GPST, the RINEX Galileo week is GPS-aligned), BeiDou
  BDT = GPST − 14 s with BDT week 0 = GPS week 1356, GLONASS tb from UTC by adding the
  leap seconds (header ``LEAP SECONDS`` or the table below);
- toe is built from the record's week and toe-of-week and moved by whole weeks to lie within
  half a week of toc (a record broadcast across a week boundary has its week number tied to
  toe in some writers and to toc in others);
- GLONASS positions, velocities and accelerations are metres (georinex already scales km);
  the clock is kept as RINEX writes it, −τn and +γn;
- the single-frequency group delay: GPS/QZSS TGD, BeiDou TGD1 (B1I), Galileo BGD(E1,E5b) for
  I/NAV records and BGD(E1,E5a) for F/NAV records (each matches its own clock polynomial, so
  both give the E1 clock).

SBAS and IRNSS records are skipped (no model downstream).
"""

from __future__ import annotations

import io
import logging
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from gnss_io.errors import InputError
from gnss_io.types import (
    SECONDS_PER_WEEK,
    Ephemeris,
    GlonassEphemeris,
    KeplerEphemeris,
    KlobucharParams,
)

__all__ = ["read_rinex_nav", "gps_minus_utc_s"]

logger = logging.getLogger(__name__)

_GPS_EPOCH = np.datetime64("1980-01-06T00:00:00", "ns")
_BDT_OFFSET_S = 14.0
_BDT_WEEK0 = 1356

#: GPS − UTC leap seconds, (first UTC day in force, seconds). IERS Bulletin C; none since 2017.
_LEAP_TABLE = (
    ("1999-01-01", 13), ("2006-01-01", 14), ("2009-01-01", 15),
    ("2012-07-01", 16), ("2015-07-01", 17), ("2017-01-01", 18),
)

_KEPLER = ("G", "J", "E", "C")
# georinex variable per KeplerEphemeris field, shared by every Keplerian system.
_KEPLER_VARS = {
    "af0_s": "SVclockBias", "af1_sps": "SVclockDrift", "af2_sps2": "SVclockDriftRate",
    "sqrt_a_sqrtm": "sqrtA", "e": "Eccentricity", "i0_rad": "Io", "omega0_rad": "Omega0",
    "omega_rad": "omega", "m0_rad": "M0", "delta_n_radps": "DeltaN", "idot_radps": "IDOT",
    "omega_dot_radps": "OmegaDot", "cuc_rad": "Cuc", "cus_rad": "Cus", "crc_m": "Crc",
    "crs_m": "Crs", "cic_rad": "Cic", "cis_rad": "Cis",
}
_GLONASS_VARS = ("X", "Y", "Z", "dX", "dY", "dZ", "dX2", "dY2", "dZ2", "SVclockBias", "SVrelFreqBias")
# Plausibility bounds: catch records that a truncated or damaged file left zero-filled.
_SQRT_A_RANGE = (4000.0, 7500.0)   # √m: GPS 5153, Galileo 5440, BDS MEO 5282, GEO/IGSO/QZSS 6493
_GLONASS_RADIUS_M = (24.0e6, 27.0e6)  # GLONASS orbit radius 25.5e6 m, e < 0.01


def gps_minus_utc_s(utc: NDArray[np.datetime64]) -> NDArray[np.int64]:
    """GPS − UTC in whole seconds for UTC instants (table from 1999 on), shape like ``utc``."""
    starts = np.array([np.datetime64(d, "ns") for d, _ in _LEAP_TABLE])
    values = np.array([v for _, v in _LEAP_TABLE], dtype=np.int64)
    i = np.searchsorted(starts, np.asarray(utc, dtype="datetime64[ns]"), side="right") - 1
    return values[np.clip(i, 0, values.size - 1)]


def read_rinex_nav(paths: Sequence[Path] | Path) -> tuple[tuple[Ephemeris, ...], KlobucharParams | None]:
    """Read broadcast ephemerides from RINEX 2 (``.n``, ``.g``, ``.l``) or RINEX 3 navigation files.

    Parameters
    ----------
    paths : navigation files; records of all files are merged and copies of the same broadcast
        (also when two tools wrote it with different digits) are kept once, the first read.

    Returns
    -------
    records : :class:`KeplerEphemeris` (GPS, QZSS, Galileo, BeiDou) and
        :class:`GlonassEphemeris`, sorted by satellite and toe.
    iono : GPS Klobuchar parameters from the first header that has them, else None.

    Raises
    ------
    InputError
        A file is missing, not a navigation file, unreadable, holds no records, or holds a
        record with missing or physically impossible orbit values (e.g. a truncated file).
    """
    if isinstance(paths, (str, Path)):
        paths = [Path(paths)]
    records: dict[tuple, Ephemeris] = {}
    iono: KlobucharParams | None = None
    for path in paths:
        path = Path(path)
        ds, header = _load(path)
        file_records = _kepler_records(ds, path) + _glonass_records(ds, header, path)
        if not file_records:
            raise InputError(f"{path}: no GPS/GLONASS/Galileo/BeiDou/QZSS ephemeris records")
        for rec in file_records:
            records.setdefault(_dedup_key(rec), rec)
        if iono is None:
            iono = _klobuchar(ds)
        logger.debug("%s: %d records", path, len(file_records))
    out = sorted(records.values(), key=lambda r: (r.sat_id, r.toe_gps_s))
    return tuple(out), iono


# --------------------------------------------------------------------------- loading

def _load(path: Path):
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    header = _georinex(path, lambda g: g.rinexheader(path))
    if header.get("rinextype") != "nav":
        raise InputError(f"{path}: not a RINEX navigation file (type {header.get('rinextype')!r})")
    rinex3 = float(header.get("version", 0)) >= 3
    ds = _georinex(path, lambda g: g.load(path))
    if ds is None or "time" not in ds.sizes or "sv" not in ds.sizes or "SVclockBias" not in ds:
        raise InputError(f"{path}: no ephemeris records")
    n_text = _count_record_lines(path, rinex3)
    if _n_parsed(ds) >= n_text:
        return ds, header
    if rinex3:  # georinex drops a RINEX 3 record with an unparsable number silently
        raise InputError(f"{path}: {n_text - _n_parsed(ds)} of {n_text} navigation records are malformed")
    # georinex skips *every* record of a satellite that has two records with the same epoch
    # (receivers repeat ephemerides): keep the first of each (satellite, epoch) and reload.
    text, n_unique = _rinex2_first_per_epoch(path)
    logger.debug("%s: %d repeated (satellite, epoch) records skipped", path, n_text - n_unique)
    ds = _georinex(path, lambda g: g.load(text))
    if _n_parsed(ds) < n_unique:
        logger.warning("%s: %d of %d records unreadable", path, n_unique - _n_parsed(ds), n_unique)
    return ds, header


def _georinex(path: Path, call):
    """Run a georinex call; its bare exceptions on bad text become one-line InputErrors."""
    import georinex

    try:
        with warnings.catch_warnings():
            # georinex's RINEX 3 merge triggers xarray FutureWarnings once per satellite.
            warnings.simplefilter("ignore")
            return call(georinex)
    except Exception as err:  # ValueError/IndexError/KeyError/AssertionError/... from the parser
        msg = " ".join(str(err).split())[:160]
        raise InputError(f"{path}: not a readable RINEX navigation file ({type(err).__name__}: {msg})") from None


def _n_parsed(ds) -> int:
    return int(np.isfinite(np.asarray(ds["SVclockBias"].values, dtype=np.float64)).sum())


def _is_record_line(line: str, rinex3: bool) -> bool:
    if rinex3:
        return (line[:1] in "GRECJSI" and line[1:3].strip().isdigit() and line[3:4] == " "
                and line[4:8].isdigit())
    return line[:2].strip().isdigit()


def _count_record_lines(path: Path, rinex3: bool) -> int:
    """Records in the text (first lines of records), to catch what georinex drops silently.

    Compressed files are not scanned (returns 0: the check is skipped).
    """
    try:
        with open(path, encoding="ascii") as f:
            for line in f:
                if "END OF HEADER" in line:
                    break
            return sum(_is_record_line(line, rinex3) for line in f)
    except UnicodeDecodeError:
        return 0


def _rinex2_first_per_epoch(path: Path) -> tuple[io.StringIO, int]:
    """RINEX 2 text with only the first record of each (satellite, epoch), and their number."""
    lines = path.read_text(encoding="ascii").splitlines(keepends=True)
    end = next(i for i, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    out, seen, keep = lines[:end], set(), True
    for line in lines[end:]:
        if _is_record_line(line, rinex3=False):
            key = line[:22].replace(" ", "")
            keep = key not in seen
            seen.add(key)
        if keep:
            out.append(line)
    return io.StringIO("".join(out)), len(seen)


def _gps_seconds_of(times: NDArray[np.datetime64]) -> NDArray[np.float64]:
    """datetime64 in a GPS-aligned scale -> seconds since the GPS epoch, without float loss."""
    ns = (np.asarray(times, dtype="datetime64[ns]") - _GPS_EPOCH).astype(np.int64)
    return (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000) * 1e-9


def _column(ds, name: str, ti: NDArray[np.int64], si: NDArray[np.int64]) -> NDArray[np.float64]:
    if name not in ds:
        return np.full(ti.shape[0], np.nan)
    return np.asarray(ds[name].values, dtype=np.float64)[ti, si]


def _rows(ds, systems: tuple[str, ...]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.str_]]:
    """(time index, sv index, sat id) of the records of ``systems`` present in ``ds``."""
    sv_raw = np.asarray(ds["sv"].values).astype(str)
    sat = np.array([s[:3] for s in sv_raw.tolist()], dtype="<U3")  # "E08_1" -> "E08" (georinex duplicates)
    wanted = np.isin(sat.astype("<U1"), systems)
    present = np.isfinite(np.asarray(ds["SVclockBias"].values, dtype=np.float64)) & wanted[None, :]
    ti, si = np.nonzero(present)
    return ti, si, sat[si]


def _bad(path: Path, what: str, sat: NDArray[np.str_], times, mask: NDArray[np.bool_]) -> None:
    if np.any(mask):
        i = int(np.flatnonzero(mask)[0])
        raise InputError(f"{path}: {int(mask.sum())} record(s) with {what} (first: {sat[i]} at "
                         f"{np.datetime_as_string(times[i], unit='s')}); truncated or damaged file?")


# --------------------------------------------------------------------------- Keplerian systems

def _kepler_records(ds, path: Path) -> list[KeplerEphemeris]:
    ti, si, sat = _rows(ds, _KEPLER)
    if ti.size == 0:
        return []
    system = sat.astype("<U1")
    times = np.asarray(ds["time"].values)[ti]
    col = {f: _column(ds, v, ti, si) for f, v in _KEPLER_VARS.items()}
    toe_sow = _column(ds, "Toe", ti, si)

    is_c, is_e = system == "C", system == "E"
    src = _column(ds, "DataSrc", ti, si)
    fnav = is_e & np.isfinite(src) & ((np.nan_to_num(src).astype(np.int64) & 0x100) != 0)
    tgd = np.select(
        [is_c, fnav, is_e],
        [_column(ds, "TGD1", ti, si), _column(ds, "BGDe5a", ti, si), _column(ds, "BGDe5b", ti, si)],
        _column(ds, "TGD", ti, si),
    )
    health = np.where(is_c, _column(ds, "SatH1", ti, si), _column(ds, "health", ti, si))

    required = np.stack(list(col.values()) + [toe_sow, tgd, health], axis=1)
    _bad(path, "missing orbit/clock values", sat, times, ~np.all(np.isfinite(required), axis=1))
    sqrt_a = col["sqrt_a_sqrtm"]
    _bad(path, "an impossible orbit (sqrt(A) or e out of range)", sat, times,
         (sqrt_a < _SQRT_A_RANGE[0]) | (sqrt_a > _SQRT_A_RANGE[1]) | (col["e"] < 0) | (col["e"] >= 0.5)
         | (toe_sow < 0) | (toe_sow > SECONDS_PER_WEEK))

    offset = np.where(is_c, _BDT_OFFSET_S, 0.0)
    toc = _gps_seconds_of(times) + offset
    week = np.select([is_c, is_e], [_column(ds, "BDTWeek", ti, si) + _BDT_WEEK0, _column(ds, "GALWeek", ti, si)],
                     _column(ds, "GPSWeek", ti, si))
    week = np.where(np.isfinite(week), week, np.floor(toc / SECONDS_PER_WEEK))
    toe = week * SECONDS_PER_WEEK + toe_sow + offset
    toe = toe + np.rint((toc - toe) / SECONDS_PER_WEEK) * SECONDS_PER_WEEK  # week rollover toc vs toe

    iode = np.select([is_c, is_e], [_column(ds, "AODE", ti, si), _column(ds, "IODnav", ti, si)],
                     _column(ds, "IODE", ti, si))
    ura = np.where(is_e, _column(ds, "SISA", ti, si), _column(ds, "SVacc", ti, si))
    fit_raw = _column(ds, "FitIntvl", ti, si)
    fit_h = np.select(
        [system == "G", system == "J"],
        # GPS: hours (0 = unknown -> 4 h); QZSS: flag, 0 = 2 h, 1 = longer (take 4 h).
        [np.where(np.isfinite(fit_raw) & (fit_raw >= 4), fit_raw, 4.0), np.where(fit_raw == 1, 4.0, 2.0)],
        4.0,
    )

    lists = {f: c.tolist() for f, c in col.items()}
    toc_l, toe_l, tgd_l, ura_l, fit_l = toc.tolist(), toe.tolist(), tgd.tolist(), ura.tolist(), (fit_h * 3600.0).tolist()
    iode_l = np.where(np.isfinite(iode), iode, -1).astype(np.int64).tolist()
    health_l = health.astype(np.int64).tolist()
    sat_l = sat.tolist()
    return [
        KeplerEphemeris(
            sat_id=sat_l[i], toc_gps_s=toc_l[i], toe_gps_s=toe_l[i], tgd_s=tgd_l[i],
            iode=iode_l[i], health=health_l[i], ura_m=ura_l[i], fit_interval_s=fit_l[i],
            **{f: lists[f][i] for f in _KEPLER_VARS},
        )
        for i in range(ti.size)
    ]


# --------------------------------------------------------------------------- GLONASS

def _glonass_records(ds, header: dict, path: Path) -> list[GlonassEphemeris]:
    ti, si, sat = _rows(ds, ("R",))
    if ti.size == 0:
        return []
    times = np.asarray(ds["time"].values)[ti]
    v = {name: _column(ds, name, ti, si) for name in _GLONASS_VARS}
    health = _column(ds, "health", ti, si)
    slot = _column(ds, "FreqNum", ti, si)
    required = np.stack(list(v.values()) + [health, slot], axis=1)
    _bad(path, "missing GLONASS state values", sat, times, ~np.all(np.isfinite(required), axis=1))
    p = np.stack([v["X"], v["Y"], v["Z"]], axis=1)
    radius = np.linalg.norm(p, axis=1)
    _bad(path, "an impossible GLONASS position", sat, times,
         (radius < _GLONASS_RADIUS_M[0]) | (radius > _GLONASS_RADIUS_M[1]))

    leap = _header_leap_seconds(header)
    leap_s = np.full(ti.size, leap, dtype=np.float64) if leap is not None else gps_minus_utc_s(times).astype(np.float64)
    toe = _gps_seconds_of(times) + leap_s  # RINEX GLONASS epochs are UTC (tb)

    vel = np.stack([v["dX"], v["dY"], v["dZ"]], axis=1)
    acc = np.stack([v["dX2"], v["dY2"], v["dZ2"]], axis=1)
    toe_l, p_l, vel_l, acc_l = toe.tolist(), p.tolist(), vel.tolist(), acc.tolist()
    bias_l, rel_l = v["SVclockBias"].tolist(), v["SVrelFreqBias"].tolist()
    slot_l, health_l, sat_l = slot.astype(np.int64).tolist(), health.astype(np.int64).tolist(), sat.tolist()
    return [
        GlonassEphemeris(
            sat_id=sat_l[i], toe_gps_s=toe_l[i], p_ecef_m=tuple(p_l[i]), v_ecef_mps=tuple(vel_l[i]),
            a_ecef_mps2=tuple(acc_l[i]), clk_bias_s=bias_l[i], clk_rel_freq=rel_l[i],
            freq_slot=slot_l[i], health=health_l[i],
        )
        for i in range(ti.size)
    ]


def _header_leap_seconds(header: dict) -> int | None:
    text = header.get("LEAP SECONDS")
    if not text:
        return None
    try:
        return int(str(text)[:6])
    except ValueError:
        return None


# --------------------------------------------------------------------------- header, dedup

def _klobuchar(ds) -> KlobucharParams | None:
    coeff = ds.attrs.get("ionospheric_corr_GPS")
    if coeff is None:
        return None
    c = np.asarray(coeff, dtype=np.float64).reshape(-1)
    if c.size != 8 or not np.all(np.isfinite(c)):
        return None
    return KlobucharParams(alpha=tuple(c[:4].tolist()), beta=tuple(c[4:].tolist()))  # type: ignore[arg-type]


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
