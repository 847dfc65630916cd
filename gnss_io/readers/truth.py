"""Reference trajectories: libRSF ``point3`` lines, CSV ``week,tow,lat,lon,h``, RTKLIB ``.pos``.

All become :class:`~gnss_io.types.TruthSamples` (ECEF metres, GPS seconds).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pymap3d

from gnss_io.errors import InputError
from gnss_io.types import SECONDS_PER_WEEK, TruthSamples, gps_seconds

__all__ = ["read_truth", "read_librsf_truth", "read_csv_truth", "read_rtklib_pos", "read_librsf_rows"]

logger = logging.getLogger(__name__)


def read_truth(path: Path, *, time_offset_s: float = 0.0, gps_week: int | None = None,
               height_offset_m: float = 0.0) -> TruthSamples:
    """Read a reference trajectory, detecting the format from the content.

    ``time_offset_s`` and ``gps_week`` apply to formats with relative time (libRSF): GPS time of
    week = t + ``time_offset_s`` in week ``gps_week``. ``height_offset_m`` is added to the heights
    of lat/lon/height formats: the geoid undulation N when a file gives heights above sea level
    (h_ellipsoid = H + N; RTKLIB writes either, and its header does not always say which).
    """
    path = Path(path)
    head = _head(path)
    if head.lstrip().startswith("point3"):
        if gps_week is None:
            raise InputError(f"{path}: libRSF truth has relative time; the GPS week is unknown")
        return read_librsf_truth(path, time_offset_s=time_offset_s, gps_week=gps_week)
    if head.startswith("%") or "GPST" in head[:2000]:
        return read_rtklib_pos(path, height_offset_m=height_offset_m)
    return read_csv_truth(path, height_offset_m=height_offset_m)


def _head(path: Path) -> str:
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    with open(path, "r", errors="replace") as f:
        return f.read(4096)


def read_librsf_rows(path: Path, kind: str) -> np.ndarray:
    """All numeric columns of the lines starting with ``kind`` (``point3``, ``odom3``...), shape (M, K)."""
    path = Path(path)
    _head(path)
    rows = []
    with open(path, "r", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            if not line.startswith(kind + " "):
                continue
            try:
                rows.append([float(x) for x in line.split()[1:]])
            except ValueError:
                raise InputError(f"{path}:{line_no}: malformed {kind} line") from None
    if not rows:
        raise InputError(f"{path}: no '{kind}' lines")
    width = min(len(r) for r in rows)
    return np.array([r[:width] for r in rows], dtype=np.float64)


def read_librsf_truth(path: Path, *, time_offset_s: float, gps_week: int) -> TruthSamples:
    """libRSF ground truth: ``point3 t x y z`` + 9 covariance columns; ECEF metres, relative t."""
    a = read_librsf_rows(path, "point3")
    if a.shape[1] < 4:
        raise InputError(f"{path}: point3 lines need t x y z")
    t = gps_seconds(gps_week, a[:, 0] + time_offset_s)
    order = np.argsort(t, kind="stable")
    return TruthSamples.from_positions(np.asarray(t)[order], a[order, 1:4])


def read_csv_truth(path: Path, *, height_offset_m: float = 0.0) -> TruthSamples:
    """CSV with a header naming ``week,tow,lat,lon,h`` (degrees, metres above the ellipsoid)."""
    path = Path(path)
    _head(path)
    try:
        data = np.genfromtxt(path, delimiter=",", names=True, dtype=np.float64)
    except ValueError as err:
        raise InputError(f"{path}: malformed CSV truth ({err})") from None
    need = ("week", "tow", "lat", "lon", "h")
    if data.dtype.names is None or not set(need) <= set(data.dtype.names):
        raise InputError(f"{path}: truth CSV needs the columns {','.join(need)}")
    data = np.atleast_1d(data)
    cols = {k: data[k] for k in need}
    if any(np.isnan(v).any() for v in cols.values()):
        raise InputError(f"{path}: truth CSV has empty or non-numeric cells")
    x, y, z = pymap3d.geodetic2ecef(cols["lat"], cols["lon"], cols["h"] + height_offset_m)
    return TruthSamples.from_positions(gps_seconds(cols["week"], cols["tow"]), np.column_stack([x, y, z]))


def read_rtklib_pos(path: Path, *, height_offset_m: float = 0.0) -> TruthSamples:
    """RTKLIB ``.pos`` solution: GPST as ``yyyy/mm/dd hh:mm:ss.sss`` or ``week tow``, then
    lat/lon/height (deg, m) or ECEF x/y/z (m); velocities ``vn ve vu`` when present."""
    path = Path(path)
    head = _head(path)
    header = [ln for ln in head.splitlines() if ln.startswith("%")]
    colline = header[-1] if header else ""
    if "UTC" in colline or "JST" in colline:
        raise InputError(f"{path}: .pos times are not GPST (write the solution in GPST)")
    ecef = "x-ecef" in colline
    rows_t, rows_p, rows_v = [], [], []
    with open(path, "r", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            if not line.strip() or line.startswith("%"):
                continue
            parts = line.split()
            try:
                if "/" in parts[0]:
                    ymd = np.datetime64(parts[0].replace("/", "-") + "T" + parts[1], "ns")
                    t = (ymd - np.datetime64("1980-01-06T00:00:00", "ns")).astype(np.int64) / 1e9
                    vals = parts[2:]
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
    if not rows_t:
        raise InputError(f"{path}: no solution lines")
    t = np.array(rows_t)
    p = np.array(rows_p)
    if not ecef:
        x, y, z = pymap3d.geodetic2ecef(p[:, 0], p[:, 1], p[:, 2] + height_offset_m)
        p = np.column_stack([x, y, z])
    v_neu = np.array(rows_v)
    v_ecef = np.full_like(v_neu, np.nan)
    if np.isfinite(v_neu).any() and not ecef:
        lat, lon, _ = pymap3d.ecef2geodetic(p[:, 0], p[:, 1], p[:, 2])
        ve, vn, vu = v_neu[:, 1], v_neu[:, 0], v_neu[:, 2]
        vx, vy, vz = pymap3d.enu2uvw(ve, vn, vu, lat, lon)
        v_ecef = np.column_stack([vx, vy, vz])
    n = len(t)
    return TruthSamples(t, p, v_ecef, np.full((n, 4), np.nan))
