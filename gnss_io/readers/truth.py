"""Reference trajectories in the formats real data sets ship.

Accepted, detected from the content (``fmt="auto"``) where that is unambiguous:

- ``librsf``: libRSF ``point3 t x y z ...`` lines (ECEF metres, time relative to a given offset);
- ``rtklib``: RTKLIB ``.pos`` solutions (GPST, lat/lon/height or ECEF);
- ``csv``: a CSV whose header names the columns, e.g. ``week,tow,lat,lon,h`` or the UrbanNav /
  gnss_lib_py style ``GPS TOW (s),GPS Week,Latitude (deg),Longitude (deg),Ellipsoid Height (m),...``;
- ``week-tow``: headerless ``week,tow,lat,lon,h``;
- ``tow-tow``: headerless ``tow,tow,lat,lon,h`` (GraphGNSSLib's Hong Kong ``groundTruth_TST.csv``);
  the GPS week comes from the observations;
- ``inertial-explorer``: NovAtel Inertial Explorer / SPAN text exports: header lines, a column-name
  line such as ``UTCTime Week GPSTime Lat(D M S) Lon(D M S) H-Ell ...`` or
  ``CorrTime Date Latitude Longitude H-Ell ...`` (units ``(+/-D M S)`` on the next line),
  whitespace-separated rows with latitude/longitude as signed ``D M S.sss`` triples or degrees;
- ``columns``: anything else, through an explicit :class:`TruthColumns` mapping.

Every reader returns complete, plausible, time-ordered :class:`~gnss_io.types.TruthSamples`
(ECEF metres, GPS seconds since 1980-01-06) or raises one :class:`~plumbing.errors.InputError`:
a last line cut off mid-record, NaN/inf, latitudes beyond ±90°, heights outside
−1 km…+100 km (ECEF positions are checked through their geodetic height), times that go
backwards or repeat with a different position, an empty file or one with only a header.
Rows that are exact copies of the previous row (same time, same position) are dropped with a
warning: some exporters repeat the last epoch.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Sequence

import numpy as np
import pymap3d

from plumbing.errors import InputError
from gnss_io.types import SECONDS_PER_WEEK, TruthSamples, gps_seconds

__all__ = ["TRUTH_FORMATS", "TruthFormat", "TruthColumns", "parse_truth_columns", "read_truth", "static_truth",
           "read_librsf_truth", "read_csv_truth", "read_rtklib_pos", "read_inertial_explorer",
           "read_columns_truth", "read_librsf_rows", "detect_truth_format"]

logger = logging.getLogger(__name__)

class TruthFormat(str, Enum):
    """Reference-file formats; ``AUTO`` detects one of the others from the content."""

    AUTO = "auto"
    LIBRSF = "librsf"
    RTKLIB = "rtklib"
    CSV = "csv"
    WEEK_TOW = "week-tow"
    TOW_TOW = "tow-tow"
    INERTIAL_EXPLORER = "inertial-explorer"
    COLUMNS = "columns"


#: Format names accepted by :func:`read_truth` and ``--truth-format``.
TRUTH_FORMATS = tuple(f.value for f in TruthFormat)

#: Plausible heights of a reference point above the WGS-84 ellipsoid (Dead Sea shore to
#: stratospheric balloons); outside it a number is a cut-off or wrong-column value, not a position.
H_MIN_M, H_MAX_M = -1_000.0, 100_000.0
#: GPS week numbers of any real recording (week 0 = 1980-01-06; 10000 is the year 2171).
WEEK_MAX = 10_000

_ACCEPTED = ("libRSF point3 lines; RTKLIB .pos (GPST); CSV with a header naming week,tow,lat,lon,h "
             "(or 'GPS TOW (s),GPS Week,Latitude (deg),Longitude (deg),Ellipsoid Height (m)'); "
             "headerless week,tow,lat,lon,h or tow,tow,lat,lon,h; NovAtel Inertial Explorer exports "
             "(Week GPSTime Lat(D M S) Lon(D M S) H-Ell)")
_HOW = ("give the layout with --truth-format columns --truth-columns week=0,tow=1,lat=2,lon=3,h=4 "
        "(or tow=0,lat=2,... with the week taken from the observations), --truth-angle-unit dms and "
        "--truth-delimiter if needed; or --truth-static LAT,LON,H for a static receiver")


@dataclass(frozen=True)
class TruthColumns:
    """Explicit layout of a delimited reference file (0-based field indices).

    ``week_col`` is None when the file has only time of week (the week then comes from the
    observations). With ``angle_unit="dms"`` a latitude/longitude field holds ``D M S.sss``
    (signed degrees, or a trailing/leading ``N/S/E/W``); in a whitespace-delimited file the
    triple spans three fields starting at ``lat_col``/``lon_col``. ``delimiter`` None: comma if the
    first data line has one, else semicolon, else whitespace. Leading lines that are not numeric
    (headers) and lines starting with ``#`` or ``%`` are skipped.
    """

    tow_col: int
    lat_col: int
    lon_col: int
    h_col: int
    week_col: int | None = None
    angle_unit: str = "deg"
    delimiter: str | None = None

    def __post_init__(self) -> None:
        if self.angle_unit not in ("deg", "dms"):
            raise InputError(f"--truth-angle-unit: 'deg' or 'dms' expected, got {self.angle_unit!r}")
        cols = [c for c in (self.week_col, self.tow_col, self.lat_col, self.lon_col, self.h_col) if c is not None]
        if any(c < 0 for c in cols):
            raise InputError("--truth-columns: column indices are 0-based and not negative")


def parse_truth_columns(text: str, *, angle_unit: str = "deg", delimiter: str | None = None) -> TruthColumns:
    """``"week=0,tow=1,lat=2,lon=3,h=4"`` (or without ``week``) -> :class:`TruthColumns`.

    ``delimiter`` may be a character or ``tab``/``space``/``whitespace``.
    """
    keys = {"week", "tow", "lat", "lon", "h"}
    cols: dict[str, int] = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        key = key.strip().lower()
        if not sep or key not in keys or key in cols:
            raise InputError(f"--truth-columns: expected KEY=INDEX pairs with keys from week,tow,lat,lon,h "
                             f"(each once), got {text!r}")
        try:
            cols[key] = int(value)
        except ValueError:
            raise InputError(f"--truth-columns: {key}={value!r} is not a column index") from None
    missing = sorted({"tow", "lat", "lon", "h"} - set(cols))
    if missing:
        raise InputError(f"--truth-columns: missing {','.join(missing)} (week is optional), got {text!r}")
    if len(set(cols.values())) != len(cols):
        raise InputError(f"--truth-columns: two quantities share a column in {text!r}")
    named = {"tab": "\t", "space": None, "whitespace": None}
    if delimiter is not None and delimiter.lower() in named:
        delimiter = named[delimiter.lower()]
    elif delimiter is not None and len(delimiter) != 1:
        raise InputError(f"--truth-delimiter: one character or tab/space expected, got {delimiter!r}")
    return TruthColumns(week_col=cols.get("week"), tow_col=cols["tow"], lat_col=cols["lat"],
                        lon_col=cols["lon"], h_col=cols["h"], angle_unit=angle_unit, delimiter=delimiter)


# --------------------------------------------------------------------------- entry point

def read_truth(path: Path, *, time_offset_s: float = 0.0, gps_week: int | None = None,
               height_offset_m: float = 0.0, fmt: TruthFormat | str = TruthFormat.AUTO,
               columns: TruthColumns | None = None) -> TruthSamples:
    """Read a reference trajectory.

    Parameters
    ----------
    path : reference file.
    time_offset_s : for libRSF (relative time): GPS time of week = t + ``time_offset_s``.
    gps_week : GPS week of the observations; used by formats without a week (libRSF,
        ``tow-tow``, a CSV/columns layout with only time of week, Inertial Explorer without ``Week``).
        Rows are then in that one week (a file crossing a week boundary goes backwards in time and
        is refused).
    height_offset_m : added to the heights of lat/lon/height formats: the geoid undulation N when a
        file gives heights above sea level (h_ellipsoid = H + N).
    fmt : a :class:`TruthFormat` (or its value); ``auto`` detects the format from the content.
    columns : the layout for ``fmt="columns"`` (given ``columns``, ``auto`` means ``columns``).

    Returns
    -------
    TruthSamples with ``t_gps_s`` (N,) strictly increasing (GPS seconds) and ``p_ecef_m`` (N, 3).
    """
    path = Path(path)
    try:
        fmt = TruthFormat(fmt)
    except ValueError:
        raise InputError(f"--truth-format: one of {', '.join(TRUTH_FORMATS)} expected, got {fmt!r}") from None
    if columns is not None and fmt not in (TruthFormat.AUTO, TruthFormat.COLUMNS):
        raise InputError(f"--truth-columns describes a column layout; it cannot be used with "
                         f"--truth-format {fmt.value}")
    if fmt is TruthFormat.COLUMNS and columns is None:
        raise InputError("--truth-format columns needs --truth-columns (e.g. week=0,tow=1,lat=2,lon=3,h=4)")
    if columns is not None:
        fmt = TruthFormat.COLUMNS
    if fmt is TruthFormat.AUTO:
        fmt = detect_truth_format(path)
        logger.info("%s: reference format %s", path, fmt.value)
    if fmt is TruthFormat.LIBRSF:
        if gps_week is None:
            raise InputError(f"{path}: libRSF truth has relative time; the GPS week is unknown")
        return read_librsf_truth(path, time_offset_s=time_offset_s, gps_week=gps_week)
    if fmt is TruthFormat.RTKLIB:
        return read_rtklib_pos(path, height_offset_m=height_offset_m)
    if fmt is TruthFormat.INERTIAL_EXPLORER:
        return read_inertial_explorer(path, gps_week=gps_week, height_offset_m=height_offset_m)
    if fmt is TruthFormat.CSV:
        return read_csv_truth(path, height_offset_m=height_offset_m, gps_week=gps_week)
    if fmt is TruthFormat.WEEK_TOW:
        columns = TruthColumns(week_col=0, tow_col=1, lat_col=2, lon_col=3, h_col=4)
    elif fmt is TruthFormat.TOW_TOW:
        columns = TruthColumns(tow_col=0, lat_col=2, lon_col=3, h_col=4)
    assert columns is not None
    return read_columns_truth(path, columns, gps_week=gps_week, height_offset_m=height_offset_m)


def static_truth(lat_deg: float, lon_deg: float, h_m: float, t_gps_s: np.ndarray) -> TruthSamples:
    """A surveyed point as the reference at every time of ``t_gps_s`` (N,) (a static receiver).

    ``h_m`` is above the WGS-84 ellipsoid.
    """
    llh = np.array([[lat_deg, lon_deg, h_m]], dtype=np.float64)
    _check_llh("--truth-static", llh[:, 0], llh[:, 1], llh[:, 2], None)
    t = np.unique(np.asarray(t_gps_s, dtype=np.float64))
    if len(t) == 0:
        raise InputError("--truth-static: there are no observation epochs to attach the point to")
    p = np.array(pymap3d.geodetic2ecef(lat_deg, lon_deg, h_m), dtype=np.float64)
    return TruthSamples.from_positions(t, np.broadcast_to(p, (len(t), 3)).copy())


# --------------------------------------------------------------------------- detection

_IE_TIME = ("gpstime", "corrtime")


def detect_truth_format(path: Path) -> TruthFormat:
    """The format of ``path``, or one InputError that lists the accepted ones."""
    lines, _ = _lines(path)
    content = [(n, ln) for n, ln in lines if ln.strip()]
    if not content:
        raise InputError(f"{path}: empty reference file")
    first = content[0][1].lstrip()
    if first.startswith("point3") or any(ln.startswith("point3 ") for _, ln in content[:200]):
        return TruthFormat.LIBRSF
    if first.startswith("%") or any("GPST" in ln for _, ln in content[:50] if ln.startswith("%")):
        return TruthFormat.RTKLIB
    for _, ln in content[:100]:
        toks = _ie_names(ln)
        if "h-ell" in toks and any(t in toks for t in _IE_TIME):
            return TruthFormat.INERTIAL_EXPLORER
    data = [ln for _, ln in content if not ln.lstrip().startswith(("#", "%"))]
    if not data:
        raise InputError(f"{path}: the reference file has only comments")
    if _fields(data[0], _sniff_delimiter(data[0])) and not _is_numeric_row(data[0]):
        if _csv_header_map(data[0]) is not None:
            return TruthFormat.CSV
        raise InputError(f"{path}: unknown reference-trajectory format (first line {_show(data[0])}); "
                         f"accepted: {_ACCEPTED}; {_HOW}")
    return _detect_headerless(path, data)


def _detect_headerless(path: Path, data: list[str]) -> TruthFormat:
    """``week-tow`` or ``tow-tow`` for headerless numeric rows, decided on all rows."""
    delim = _sniff_delimiter(data[0])
    # The first 2000 rows decide (a time-of-week column changes within them, a week does not);
    # the reader then checks every row.
    rows = [_fields(ln, delim) for ln in data[:2000]]
    width = len(rows[0])
    if width < 5:
        raise InputError(f"{path}: unknown reference-trajectory format (first line {_show(data[0])}); "
                         f"accepted: {_ACCEPTED}; {_HOW}")
    # Detection looks at the leading columns of complete, finite rows only; the reader then
    # refuses the others with their line numbers.
    a = np.array([[_to_float(v) for v in r[:5]] for r in rows if len(r) == width], dtype=np.float64)
    a = a[np.all(np.isfinite(a), axis=1)]
    if len(a) == 0:
        raise InputError(f"{path}: no complete numeric reference rows (first line {_show(data[0])})")
    c0, c1 = a[:, 0], a[:, 1]
    looks_llh = bool(np.all(np.abs(a[:, 2]) <= 90) and np.all(np.abs(a[:, 3]) <= 360))
    if looks_llh and np.array_equal(c0, c1) and np.all((c0 >= 0) & (c0 <= SECONDS_PER_WEEK)):
        return TruthFormat.TOW_TOW
    # A week column is integral, in range and (1 Hz or faster rows) changes at most once: a
    # time-of-week column in the same place would take one value per row.
    is_week = (np.all(c0 == np.round(c0)) and np.all((c0 >= 0) & (c0 < WEEK_MAX))
               and len(np.unique(c0)) <= 2 and np.all((c1 >= 0) & (c1 <= SECONDS_PER_WEEK)))
    if looks_llh and is_week and not np.array_equal(c0, c1):
        return TruthFormat.WEEK_TOW
    raise InputError(f"{path}: headerless reference rows are ambiguous (first line {_show(data[0])}): neither "
                     f"week,tow,lat,lon,h nor tow,tow,lat,lon,h fits every row; {_HOW}")


# --------------------------------------------------------------------------- text helpers

def _lines(path: Path) -> tuple[list[tuple[int, str]], bool]:
    """(line number, text without the newline) of every line, and whether the last line ends with
    a newline (a line without it at the end of a file is where a copy or a write was cut off)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        text = path.read_text(errors="replace")
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror})") from None
    # A byte-order mark (Windows exports) is not part of the first field.
    return list(enumerate(text.lstrip("\ufeff").splitlines(), start=1)), text.endswith(("\n", "\r"))


def _sniff_delimiter(line: str) -> str | None:
    for d in (",", ";", "\t"):
        if d in line:
            return d
    return None


def _fields(line: str, delimiter: str | None) -> list[str]:
    if delimiter is None:
        return line.split()
    parts = [p.strip() for p in line.strip().split(delimiter)]
    # A trailing delimiter (``a,b,c,``) adds no field.
    return parts[:-1] if parts and parts[-1] == "" and len(parts) > 1 else parts


def _split(line: str, delimiter: str | None) -> list[str]:
    """Fields of a data row, unstripped (``float`` ignores the blanks around a number)."""
    return line.split(delimiter) if delimiter is not None else line.split()


def _to_float(s: str) -> float:
    try:
        return float(s)
    except ValueError:
        return np.nan


def _is_numeric_row(line: str) -> bool:
    fields = _fields(line, _sniff_delimiter(line))
    try:
        [float(f) for f in fields[:5]]
    except ValueError:
        return False
    return bool(fields)


def _show(line: str) -> str:
    return repr(line[:80] + ("..." if len(line) > 80 else ""))


def _decimals(s: str) -> int:
    s = s.strip().lower().split("e")[0]
    return len(s) - s.index(".") - 1 if "." in s else 0


def _check_rows(path: Path, line_nos: Sequence[int], rows: Sequence[Sequence[str]], used: Sequence[int],
                last_complete: bool, what: str) -> None:
    """Every row has the same number of fields; a last line without its newline is not cut.

    A cut-off last number must not become a coordinate: the last row is refused when it has fewer
    fields than the others, or when it ends without a newline and one of the fields we use has fewer
    decimals than the same field in every other row (fixed-precision writers; where precision varies
    per row a cut is not detectable from the digits and the row's other checks apply).
    """
    if not rows:
        raise InputError(f"{path}: no {what} rows")
    width = len(rows[0])
    counts = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    bad = np.flatnonzero(counts != width)
    if len(bad):
        i = int(bad[0])
        if i == len(rows) - 1:
            raise InputError(f"{path}:{line_nos[i]}: the last {what} row is cut off ({counts[i]} of {width} fields); "
                             f"the file looks truncated")
        raise InputError(f"{path}:{line_nos[i]}: {counts[i]} fields where the first {what} row has {width}")
    if not last_complete and len(rows) >= 3:
        last = rows[-1]
        for c in used:
            others = {_decimals(r[c]) for r in rows[-50:-1]}
            if len(others) == 1 and _decimals(last[c]) < next(iter(others)):
                raise InputError(f"{path}:{line_nos[-1]}: the last {what} row is cut off (field {c + 1} "
                                 f"{last[c]!r} is shorter than in the other rows and the line has no newline); "
                                 f"the file looks truncated")


def _floats(path: Path, line_nos: Sequence[int], rows: Sequence[Sequence[str]], col: int, what: str) -> np.ndarray:
    """Column ``col`` of ``rows`` as floats; InputError naming the first bad line."""
    try:
        return np.array([r[col] for r in rows], dtype=np.float64)
    except IndexError:
        raise InputError(f"{path}: {what} column {col} is beyond the {len(rows[0])} fields of the rows") from None
    except ValueError:
        for n, r in zip(line_nos, rows):
            try:
                float(r[col])
            except ValueError:
                raise InputError(f"{path}:{n}: {what} {r[col]!r} is not a number") from None
        raise


# --------------------------------------------------------------------------- validation

def _check_llh(where: str, lat, lon, h, line_nos: Sequence[int] | None) -> None:
    """Finite latitude/longitude (deg) and plausible ellipsoidal height (m), each (N,); ``where``
    (a path, or an option name when ``line_nos`` is None) starts the error message."""
    for name, v in (("latitude", lat), ("longitude", lon), ("height", h)):
        bad = np.flatnonzero(~np.isfinite(v))
        if len(bad):
            raise InputError(f"{_where(where, line_nos, bad[0])}: {name} is {v[bad[0]]} (NaN/inf)")
    checks = (("latitude", lat, -90.0, 90.0, "°"), ("longitude", lon, -180.0, 360.0, "°"),
              ("height", h, H_MIN_M, H_MAX_M, " m"))
    for name, v, lo, hi, unit in checks:
        bad = np.flatnonzero((v < lo) | (v > hi))
        if len(bad):
            raise InputError(f"{_where(where, line_nos, bad[0])}: {name} {v[bad[0]]:g}{unit} is outside "
                             f"{lo:g}…{hi:g}{unit}")


def _where(where: str, line_nos: Sequence[int] | None, i: int) -> str:
    return where if line_nos is None else f"{where}:{line_nos[i]}"


def _check_week_tow(path: Path, week: np.ndarray | None, tow: np.ndarray, line_nos) -> None:
    bad = np.flatnonzero(~np.isfinite(tow) | (tow < 0) | (tow > SECONDS_PER_WEEK))
    if len(bad):
        raise InputError(f"{path}:{line_nos[bad[0]]}: time of week {tow[bad[0]]:g} s is outside 0…604800 s")
    if week is not None:
        bad = np.flatnonzero(~np.isfinite(week) | (week != np.round(week)) | (week < 0) | (week >= WEEK_MAX))
        if len(bad):
            raise InputError(f"{path}:{line_nos[bad[0]]}: GPS week {week[bad[0]]:g} is not a week number")


def _finish(path: Path, t_gps_s: np.ndarray, p_ecef_m: np.ndarray, line_nos: Sequence[int],
            v_ecef_mps: np.ndarray | None = None) -> TruthSamples:
    """Validate times and positions; drop exact repeats; return the samples."""
    t = np.asarray(t_gps_s, dtype=np.float64)
    p = np.asarray(p_ecef_m, dtype=np.float64).reshape(len(t), 3)
    line_nos = np.asarray(line_nos)
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise InputError(f"{path}:{line_nos[bad[0]]}: time is {t[bad[0]]} (NaN/inf)")
    bad = np.flatnonzero(~np.all(np.isfinite(p), axis=1))
    if len(bad):
        raise InputError(f"{path}:{line_nos[bad[0]]}: position has NaN/inf values")
    _, _, h = pymap3d.ecef2geodetic(p[:, 0], p[:, 1], p[:, 2])
    bad = np.flatnonzero((h < H_MIN_M) | (h > H_MAX_M))
    if len(bad):
        i = bad[0]
        raise InputError(f"{path}:{line_nos[i]}: position {np.round(p[i], 3).tolist()} m is "
                         f"{h[i] / 1000:.1f} km from the Earth's surface (ECEF metres expected)")
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if len(back):
        i = back[0] + 1
        raise InputError(f"{path}:{line_nos[i]}: time goes backwards ({t[i] - t[i - 1]:+.3f} s); "
                         f"reference rows must be in time order")
    same = np.flatnonzero(dt == 0)
    if len(same):
        differ = same[np.any(p[same + 1] != p[same], axis=1)]
        if len(differ):
            i = differ[0] + 1
            raise InputError(f"{path}:{line_nos[i]}: time repeats with a different position "
                             f"(also on line {line_nos[i - 1]})")
        logger.warning("%s: dropped %d exact repeats of the previous row", path, len(same))
        keep = np.ones(len(t), dtype=bool)
        keep[same + 1] = False
        t, p = t[keep], p[keep]
        v_ecef_mps = v_ecef_mps[keep] if v_ecef_mps is not None else None
    n = len(t)
    v = np.full((n, 3), np.nan) if v_ecef_mps is None else np.asarray(v_ecef_mps, dtype=np.float64)
    return TruthSamples(t, p, v, np.full((n, 4), np.nan))


def _llh_to_ecef(lat, lon, h) -> np.ndarray:
    x, y, z = pymap3d.geodetic2ecef(lat, lon, h)
    return np.column_stack([x, y, z])


def _need_week(path: Path, gps_week: int | None, what: str) -> int:
    if gps_week is None:
        raise InputError(f"{path}: {what} gives only time of week; the GPS week is unknown "
                         f"(it comes from the observations when converting)")
    return int(gps_week)


# --------------------------------------------------------------------------- libRSF

def read_librsf_rows(path: Path, kind: str) -> np.ndarray:
    """All numeric columns of the lines starting with ``kind`` (``point3``, ``odom3``...), shape (M, K).

    Every ``kind`` line must have the same number of fields; a last line cut off mid-record is refused.
    """
    return _librsf_rows(Path(path), kind)[1]


def _librsf_rows(path: Path, kind: str) -> tuple[list[int], np.ndarray]:
    lines, last_complete = _lines(path)
    if lines and not last_complete and (kind + " ").startswith(lines[-1][1]):
        # "poi" at the end of the file: a record cut before its first number.
        raise InputError(f"{path}:{lines[-1][0]}: the last line {lines[-1][1]!r} is a {kind} record cut off "
                         f"before its numbers; the file looks truncated")
    picked = [(n, ln.split()[1:]) for n, ln in lines if ln.startswith(kind + " ")]
    if not picked:
        raise InputError(f"{path}: no '{kind}' lines")
    line_nos = [n for n, _ in picked]
    rows = [r for _, r in picked]
    # The time and the three values after it are what readers use.
    _check_rows(path, line_nos, rows, range(min(4, len(rows[0]))),
                last_complete or line_nos[-1] != lines[-1][0], kind)
    try:
        return line_nos, np.array(rows, dtype=np.float64)
    except ValueError:
        for n, r in picked:
            try:
                [float(x) for x in r]
            except ValueError:
                raise InputError(f"{path}:{n}: malformed {kind} line") from None
        raise


def read_librsf_truth(path: Path, *, time_offset_s: float, gps_week: int) -> TruthSamples:
    """libRSF ground truth: ``point3 t x y z`` + 9 covariance columns; ECEF metres, relative t."""
    path = Path(path)
    line_nos, a = _librsf_rows(path, "point3")
    if a.shape[1] < 4:
        raise InputError(f"{path}: point3 lines need t x y z")
    return _finish(path, gps_seconds(gps_week, a[:, 0] + time_offset_s), a[:, 1:4], line_nos)


# --------------------------------------------------------------------------- CSV with a header

def _norm(name: str) -> str:
    """``"GPS TOW (s)"`` -> ``"gpstow"``: lower case, units in brackets and punctuation removed."""
    return re.sub(r"[^a-z0-9]", "", re.sub(r"[\(\[].*?[\)\]]", "", name.lower()))


_CSV_ALIASES = {
    "week": {"week", "gpsweek", "gpsweeknumber", "weeknumber", "wn"},
    "tow": {"tow", "gpstow", "towsec", "towseconds", "gpstowsec", "timeofweek", "gpstimeofweek", "sow",
            "secondsofweek", "gpssow", "gpsseconds"},
    "lat": {"lat", "latitude", "latdeg", "latitudedeg", "latrxgtdeg", "latrxdeg"},
    "lon": {"lon", "long", "longitude", "londeg", "longitudedeg", "lonrxgtdeg", "lonrxdeg"},
    "h": {"h", "height", "hell", "hellipsoid", "ellipsoidheight", "ellipsoidalheight", "heightellipsoid",
          "heightellipsoidal", "altrxgtm", "altrxm", "hm"},
    "gps_millis": {"gpsmillis"},
}


def _csv_header_map(line: str) -> dict[str, int] | None:
    """Column index of each quantity named by a header line, or None if it names too few."""
    names = [_norm(f) for f in _fields(line, _sniff_delimiter(line))]
    found: dict[str, int] = {}
    for key, aliases in _CSV_ALIASES.items():
        hits = [i for i, n in enumerate(names) if n in aliases]
        if hits:
            found[key] = hits[0]
    if not {"lat", "lon", "h"} <= set(found) or not ({"tow"} & set(found) or {"gps_millis"} & set(found)):
        return None
    return found


def read_csv_truth(path: Path, *, height_offset_m: float = 0.0, gps_week: int | None = None) -> TruthSamples:
    """CSV whose header names the columns: ``week,tow,lat,lon,h`` (degrees, metres above the
    ellipsoid), the UrbanNav / gnss_lib_py style ``GPS TOW (s),GPS Week,Latitude (deg),
    Longitude (deg),Ellipsoid Height (m)`` (extra columns ignored), or gnss_lib_py's
    ``gps_millis,lat_rx_gt_deg,lon_rx_gt_deg,alt_rx_gt_m``. Without a week column the week is
    ``gps_week`` (from the observations)."""
    path = Path(path)
    lines, last_complete = _lines(path)
    content = [(n, ln) for n, ln in lines if ln.strip() and not ln.lstrip().startswith(("#", "%"))]
    if not content:
        raise InputError(f"{path}: empty reference file")
    header_no, header = content[0]
    cols = _csv_header_map(header)
    if cols is None:
        raise InputError(f"{path}:{header_no}: the header {_show(header)} does not name time (tow / GPS TOW), "
                         f"latitude, longitude and ellipsoidal height columns; {_HOW}")
    delim = _sniff_delimiter(header)
    body = content[1:]
    if not body:
        raise InputError(f"{path}: the reference file has a header and no data rows")
    line_nos = [n for n, _ in body]
    rows = [_split(ln, delim) for _, ln in body]
    used = list(cols.values())
    if len(rows[0]) < max(used) + 1:
        raise InputError(f"{path}:{line_nos[0]}: {len(rows[0])} fields, fewer than the header's columns")
    _check_rows(path, line_nos, rows, used, last_complete or line_nos[-1] != lines[-1][0], "reference")
    lat = _floats(path, line_nos, rows, cols["lat"], "latitude")
    lon = _floats(path, line_nos, rows, cols["lon"], "longitude")
    h = _floats(path, line_nos, rows, cols["h"], "height")
    _check_llh(path, lat, lon, h, line_nos)
    if "tow" in cols:
        tow = _floats(path, line_nos, rows, cols["tow"], "time of week")
        week = _floats(path, line_nos, rows, cols["week"], "GPS week") if "week" in cols else None
        _check_week_tow(path, week, tow, line_nos)
        t = gps_seconds(week if week is not None else _need_week(path, gps_week, "the CSV"), tow)
    else:
        t = _floats(path, line_nos, rows, cols["gps_millis"], "gps_millis") / 1000.0
    return _finish(path, t, _llh_to_ecef(lat, lon, h + height_offset_m), line_nos)


# --------------------------------------------------------------------------- explicit columns

_HEMI = re.compile(r"^([NSEWnsew]?)(.*?)([NSEWnsew]?)$")


def _dms_to_deg(parts: Sequence[str]) -> float:
    """``["-22", "17", "59.7"]`` / ``["22", "17", "59.7", "S"]`` / ``["22:17:59.7S"]`` -> degrees.

    The sign is taken from the text of the degrees (``-0 12 30`` is south/west) or a hemisphere
    letter; NaN for anything else.
    """
    text = " ".join(parts).strip().replace(":", " ").replace("°", " ").replace("'", " ").replace('"', " ")
    m = _HEMI.match(text)
    if m is None:
        return np.nan
    hemi = (m.group(1) + m.group(3)).upper()
    nums = m.group(2).split()
    if len(nums) != 3 or len(hemi) > 1:
        return np.nan
    try:
        d, mi, s = (float(v) for v in nums)
    except ValueError:
        return np.nan
    if not (0 <= mi < 60 and 0 <= s < 60 and float(d) == np.round(d)):
        return np.nan
    negative = nums[0].startswith("-") or hemi in ("S", "W")
    if nums[0].startswith("-") and hemi in ("N", "E"):
        return np.nan
    return (-1.0 if negative else 1.0) * (abs(d) + mi / 60.0 + s / 3600.0)


def read_columns_truth(path: Path, columns: TruthColumns, *, gps_week: int | None = None,
                       height_offset_m: float = 0.0) -> TruthSamples:
    """Delimited rows read through an explicit :class:`TruthColumns` layout (also the headerless
    ``week-tow`` and ``tow-tow`` formats)."""
    path = Path(path)
    lines, last_complete = _lines(path)
    content = [(n, ln) for n, ln in lines if ln.strip() and not ln.lstrip().startswith(("#", "%"))]
    if not content:
        raise InputError(f"{path}: empty reference file")
    delim = columns.delimiter if columns.delimiter is not None else _sniff_delimiter(content[0][1])
    if columns.delimiter is None and delim is None:
        delim = _sniff_delimiter(content[-1][1])
    # Leading lines whose time field is not a number are a header; after the first data row every
    # line is data.
    first = next((i for i, (_, ln) in enumerate(content)
                  if _first_is_number(_split(ln, delim)[columns.tow_col:columns.tow_col + 1])), None)
    if first is None:
        raise InputError(f"{path}: no numeric reference rows (only a header?)")
    body = content[first:]
    line_nos = [n for n, _ in body]
    rows = [_split(ln, delim) for _, ln in body]
    span = 3 if (columns.angle_unit == "dms" and delim is None) else 1
    used = [c for c in (columns.week_col, columns.tow_col, columns.h_col) if c is not None]
    used += [c + k for c in (columns.lat_col, columns.lon_col) for k in range(span)]
    need = max(used) + 1
    if len(rows[0]) < need:
        raise InputError(f"{path}:{line_nos[0]}: {len(rows[0])} fields, the column layout needs {need}")
    _check_rows(path, line_nos, rows, used, last_complete or line_nos[-1] != lines[-1][0], "reference")
    if columns.angle_unit == "dms" and span == 3:
        if _has_hemisphere_letters(body):
            rows = [_fold_hemispheres(r) for r in rows]
            _check_rows(path, line_nos, rows, used, True, "reference")
        lat = _dms_columns(path, line_nos, rows, columns.lat_col, "latitude")
        lon = _dms_columns(path, line_nos, rows, columns.lon_col, "longitude")
    elif columns.angle_unit == "dms":
        lat = np.array([_dms_to_deg(r[columns.lat_col:columns.lat_col + 1]) for r in rows])
        lon = np.array([_dms_to_deg(r[columns.lon_col:columns.lon_col + 1]) for r in rows])
        for name, v, c in (("latitude", lat, columns.lat_col), ("longitude", lon, columns.lon_col)):
            bad = np.flatnonzero(~np.isfinite(v))
            if len(bad):
                i = bad[0]
                raise InputError(f"{path}:{line_nos[i]}: {name} {rows[i][c].strip()!r} is not D M S.sss")
    else:
        lat = _floats(path, line_nos, rows, columns.lat_col, "latitude")
        lon = _floats(path, line_nos, rows, columns.lon_col, "longitude")
    h = _floats(path, line_nos, rows, columns.h_col, "height")
    _check_llh(path, lat, lon, h, line_nos)
    tow = _floats(path, line_nos, rows, columns.tow_col, "time of week")
    week = _floats(path, line_nos, rows, columns.week_col, "GPS week") if columns.week_col is not None else None
    _check_week_tow(path, week, tow, line_nos)
    t = gps_seconds(week if week is not None else _need_week(path, gps_week, "the reference file"), tow)
    return _finish(path, t, _llh_to_ecef(lat, lon, h + height_offset_m), line_nos)


def _first_is_number(fields: Sequence[str]) -> bool:
    try:
        float(fields[0])
    except (ValueError, IndexError):
        return False
    return True


# --------------------------------------------------------------------------- Inertial Explorer

_DMS_UNIT = re.compile(r"\(\s*(\+/-)?\s*d\s*m\s*s\s*\)", re.IGNORECASE)


def _ie_names(line: str) -> list[str]:
    """Lower-case column names of an Inertial Explorer name line (``Lat(D M S)`` kept as one name)."""
    return [t.lower() for t in _DMS_UNIT.sub("(dms)", line).split()]


_IE_NAMES = {
    "week": ("week",),
    "tow": _IE_TIME,
    "lat": ("latitude", "lat", "lat(dms)", "latitude(dms)"),
    "lon": ("longitude", "lon", "long", "lon(dms)", "longitude(dms)"),
    "h": ("h-ell",),
    "date": ("date",),
}


def read_inertial_explorer(path: Path, *, gps_week: int | None = None, height_offset_m: float = 0.0) -> TruthSamples:
    """NovAtel Inertial Explorer (Waypoint) / SPAN text export.

    Layout (IE 8.x exports; UrbanNav's SPAN-CPT references): free header lines (``Project:``,
    ``Program:``, ``Datum:`` ...), a column-name line holding ``GPSTime`` (or ``CorrTime``) and
    ``H-Ell`` and the latitude/longitude names, optionally a units line ``(sec) ... (+/-D M S)``,
    then whitespace-separated rows. Latitude/longitude are signed ``D M S.sss`` triples (three
    fields each, maybe with an ``N/S/E/W`` field) or decimal degrees; which one is read from the
    names/units (``D M S``) or, failing that, from the field count of the rows. GPS time of week
    comes from ``GPSTime``/``CorrTime`` (GPS seconds of week: IE can also export seconds of day,
    which the overlap check against the observations then refuses), the week from ``Week``, else
    from a ``Date`` column (``M/D/YYYY`` or ``YYYY/MM/DD``), else ``gps_week``. ``H-Ell`` is
    above the ellipsoid.
    """
    path = Path(path)
    lines, last_complete = _lines(path)
    name_i = None
    for i, (_, ln) in enumerate(lines):
        toks = _ie_names(ln)
        if "h-ell" in toks and any(t in toks for t in _IE_TIME):
            name_i = i
            break
    if name_i is None:
        raise InputError(f"{path}: no Inertial Explorer column-name line (GPSTime ... H-Ell)")
    names = _ie_names(lines[name_i][1])
    col: dict[str, int] = {}
    for key, options in _IE_NAMES.items():
        hits = [j for j, n in enumerate(names) if n in options]
        if hits:
            col[key] = hits[0]
    missing = [k for k in ("tow", "lat", "lon", "h") if k not in col]
    if missing:
        raise InputError(f"{path}:{lines[name_i][0]}: the column names lack {','.join(missing)}")
    # Between the names and the first row: the units line "(sec) ... (+/-D M S)", blank lines,
    # "----" rules. From the first numeric row on, every non-blank line is a row.
    body_start = next((i for i in range(name_i + 1, len(lines)) if _first_is_number(lines[i][1].split()[:1])),
                      len(lines))
    header_text = " ".join(ln for _, ln in lines[name_i:body_start])
    body = [(n, ln) for n, ln in lines[body_start:] if ln.strip()]
    if not body:
        raise InputError(f"{path}: the Inertial Explorer export has a header and no data rows")
    line_nos = [n for n, _ in body]
    rows = [ln.split() for _, ln in body]
    if _has_hemisphere_letters(body):
        # Hemisphere letters are separate fields or glued to the seconds (59.7N): fold them into a
        # sign so that every row has the plain layout of the column names.
        rows = [_fold_hemispheres(r) for r in rows]
    ndms = len(rows[0]) - len(names)
    said_dms = bool(_DMS_UNIT.search(header_text))
    if ndms == 4:
        dms = True
    elif ndms == 0 and not said_dms:
        dms = False
    else:
        raise InputError(f"{path}:{line_nos[0]}: {len(rows[0])} fields for {len(names)} column names"
                         f"{' with D M S angles' if said_dms else ''}; the layout is not an Inertial Explorer export "
                         f"this reader knows; {_HOW}")

    def field(key: str) -> int:
        # Each D M S angle before a column shifts it right by two fields.
        j = col[key]
        return j + (2 * sum(1 for k in ("lat", "lon") if col[k] < j) if dms else 0)

    used = [field(k) for k in ("tow", "h")] + ([field("week")] if "week" in col else [])
    used += [field(k) + d for k in ("lat", "lon") for d in (range(3) if dms else range(1))]
    _check_rows(path, line_nos, rows, used, last_complete or line_nos[-1] != lines[-1][0], "reference")
    if dms:
        lat = _dms_columns(path, line_nos, rows, field("lat"), "latitude")
        lon = _dms_columns(path, line_nos, rows, field("lon"), "longitude")
    else:
        lat = _floats(path, line_nos, rows, field("lat"), "latitude")
        lon = _floats(path, line_nos, rows, field("lon"), "longitude")
    h = _floats(path, line_nos, rows, field("h"), "height")
    _check_llh(path, lat, lon, h, line_nos)
    tow = _floats(path, line_nos, rows, field("tow"), "GPS time")
    if "week" in col:
        week = _floats(path, line_nos, rows, field("week"), "GPS week")
    elif "date" in col:
        week = _weeks_from_dates(path, line_nos, [r[field("date")] for r in rows])
    else:
        week = None
    _check_week_tow(path, week, tow, line_nos)
    t = gps_seconds(week if week is not None else _need_week(path, gps_week, "the Inertial Explorer export"), tow)
    return _finish(path, t, _llh_to_ecef(lat, lon, h + height_offset_m), line_nos)


_HEMI_LETTER = re.compile(r"[NSWnsw]|[Ee](?![-+0-9])")


def _has_hemisphere_letters(body: Sequence[tuple[int, str]]) -> bool:
    """Whether any row holds an N/S/E/W (not the ``e`` of an exponent): only then rows are folded."""
    return any(_HEMI_LETTER.search(ln) for _, ln in body)


def _dms_columns(path: Path, line_nos: Sequence[int], rows: Sequence[Sequence[str]], col: int,
                 what: str) -> np.ndarray:
    """Degrees (N,) from the three fields ``col, col+1, col+2`` holding ``D M S.sss``.

    The sign is read from the text of the degrees, so that ``-0 30 00.0`` is -0.5°.
    """
    d = _floats(path, line_nos, rows, col, what)
    m = _floats(path, line_nos, rows, col + 1, what)
    s = _floats(path, line_nos, rows, col + 2, what)
    negative = np.fromiter((r[col].lstrip().startswith("-") for r in rows), dtype=bool, count=len(rows))
    ok = (d == np.round(d)) & (m >= 0) & (m < 60) & (s >= 0) & (s < 60)
    bad = np.flatnonzero(~ok)
    if len(bad):
        i = bad[0]
        raise InputError(f"{path}:{line_nos[i]}: {what} {' '.join(rows[i][col:col + 3])!r} is not D M S.sss")
    return np.where(negative, -1.0, 1.0) * (np.abs(d) + m / 60.0 + s / 3600.0)


def _fold_hemispheres(fields: list[str]) -> list[str]:
    out: list[str] = []
    for f in fields:
        up = f.upper()
        if up in ("N", "S", "E", "W") and out:
            # A separate letter after the seconds: negate the degrees of that triple.
            if up in ("S", "W") and len(out) >= 3:
                out[-3] = out[-3][1:] if out[-3].startswith("-") else "-" + out[-3]
            continue
        if len(f) > 1 and up[-1] in "NSEW" and _first_is_number([f[:-1]]) and len(out) >= 2:
            out.append(f[:-1])
            if up[-1] in ("S", "W"):
                out[-3] = out[-3][1:] if out[-3].startswith("-") else "-" + out[-3]
            continue
        out.append(f)
    return out


def _weeks_from_dates(path: Path, line_nos, dates: Sequence[str]) -> np.ndarray:
    """GPS week of ``M/D/YYYY`` or ``YYYY/MM/DD`` dates (GPS time)."""
    iso = []
    for n, d in zip(line_nos, dates):
        parts = d.replace("-", "/").split("/")
        try:
            if len(parts) == 3 and len(parts[0]) == 4:
                y, m, dd = (int(v) for v in parts)
            elif len(parts) == 3:
                m, dd, y = (int(v) for v in parts)
            else:
                raise ValueError
            iso.append(np.datetime64(f"{y:04d}-{m:02d}-{dd:02d}", "D"))
        except ValueError:
            raise InputError(f"{path}:{n}: date {d!r} is not M/D/YYYY or YYYY/MM/DD") from None
    days = (np.array(iso) - np.datetime64("1980-01-06", "D")).astype(np.int64)
    return np.floor_divide(days, 7).astype(np.float64)


# --------------------------------------------------------------------------- RTKLIB .pos

def read_rtklib_pos(path: Path, *, height_offset_m: float = 0.0) -> TruthSamples:
    """RTKLIB ``.pos`` solution: GPST as ``yyyy/mm/dd hh:mm:ss.sss`` or ``week tow``, then
    lat/lon/height (deg, m) or ECEF x/y/z (m); velocities ``vn ve vu`` when present."""
    path = Path(path)
    lines, last_complete = _lines(path)
    header = [ln for _, ln in lines[:200] if ln.startswith("%")]
    colline = header[-1] if header else ""
    if "UTC" in colline or "JST" in colline:
        raise InputError(f"{path}: .pos times are not GPST (write the solution in GPST)")
    ecef = "x-ecef" in colline
    body = [(n, ln.split()) for n, ln in lines if ln.strip() and not ln.startswith("%")]
    if not body:
        raise InputError(f"{path}: no solution lines")
    line_nos = [n for n, _ in body]
    rows = [r for _, r in body]
    _check_rows(path, line_nos, rows, range(2, 5), last_complete or line_nos[-1] != lines[-1][0], "solution")
    rows_t, rows_p, rows_v = [], [], []
    for line_no, parts in body:
        try:
            if "/" in parts[0]:
                ymd = np.datetime64(parts[0].replace("/", "-") + "T" + parts[1], "ns")
                t = (ymd - np.datetime64("1980-01-06T00:00:00", "ns")).astype(np.int64) / 1e9
            else:
                t = float(parts[0]) * SECONDS_PER_WEEK + float(parts[1])
            vals = parts[2:]
            p = [float(v) for v in vals[:3]]
            v = [float(x) for x in vals[13:16]] if len(vals) >= 16 and not ecef else [np.nan] * 3
        except (ValueError, IndexError):
            raise InputError(f"{path}:{line_no}: malformed .pos line") from None
        rows_t.append(t)
        rows_p.append(p)
        rows_v.append(v)
    t = np.array(rows_t)
    p = np.array(rows_p)
    if not ecef:
        _check_llh(path, p[:, 0], p[:, 1], p[:, 2], line_nos)
        p = _llh_to_ecef(p[:, 0], p[:, 1], p[:, 2] + height_offset_m)
    v_neu = np.array(rows_v)
    v_ecef = np.full_like(v_neu, np.nan)
    if np.isfinite(v_neu).any() and not ecef:
        lat, lon, _ = pymap3d.ecef2geodetic(p[:, 0], p[:, 1], p[:, 2])
        ve, vn, vu = v_neu[:, 1], v_neu[:, 0], v_neu[:, 2]
        vx, vy, vz = pymap3d.enu2uvw(ve, vn, vu, lat, lon)
        v_ecef = np.column_stack([vx, vy, vz])
    return _finish(path, t, p, line_nos, v_ecef)
