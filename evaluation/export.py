"""A trajectory as files other tools open: KML, GPX 1.1, NMEA 0183 (GGA + RMC), RTKLIB ``.pos``.

The input is the ``trajectory.csv`` that ``fgo-run`` and ``fgo-spp`` write
(:func:`gnss_io.trajectory_csv.write_trajectory_csv`): GPS week and time of week, geodetic and ECEF
position, and per command some of ``status``/``source``, the ENU (``ve_mps``...) or ECEF
(``vx_ecef_mps``...) velocity, the satellites used (``n_kept``/``n_used``) and, where a run
writes them, position sigmas ``sdn_m``/``sde_m``/``sdu_m``. :func:`read_trajectory` turns it
into one :class:`ExportTrack` (vendor names converted once, here); the ``write_*`` functions
are pure writers of one format each.

Each format is made by a well-kept library where one exists, so that the files are what its
readers expect: KML by simplekml (LGPL-3.0, element order and namespaces), GPX by gpxpy
(Apache-2.0, schema order, time format), NMEA sentences and their checksums by pynmea2 (MIT).
RTKLIB ``.pos`` has no library; it is written in RTKLIB's own ``outsol`` layout (lat/lon
``%14.9f``, height ``%10.4f``), the layout :func:`gnss_io.readers.truth.read_rtklib_pos` reads.

Conventions, stated in each file where the format allows:

- Heights are above the WGS-84 ellipsoid everywhere. GPX ``ele`` and KML ``absolute`` altitudes
  nominally mean above mean sea level, and GGA's altitude field too: no geoid model is applied,
  so a viewer shows the track higher than a sea-level height by the geoid undulation N (GGA says
  so with a geoid separation of 0, which makes altitude + separation the ellipsoidal height).
- Times: ``.pos`` in GPST; GPX, KML and NMEA in UTC, from GPS time minus the leap seconds in
  force at the date (:func:`gnss_io.types.gps_minus_utc_s`).
- Digits: lat/lon 1e-9 deg (0.1 mm), NMEA minutes 1e-7 (0.2 mm), heights 0.1 mm, times 1 ms;
  so every format holds the CSV positions to well under 1 mm.
- Rows without a position (empty cells, ``status`` none) are left out of every format, and so
  are ``duplicate`` rows (a copy of the previous epoch at the same time).
"""

from __future__ import annotations

import csv
import datetime as dt
import logging
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
import numpy as np
import pymap3d
from numpy.typing import NDArray

from plumbing.errors import InputError
from gnss_io.readers.truth import H_MAX_M, H_MIN_M
from gnss_io.types import SECONDS_PER_WEEK, gps_minus_utc_s

__all__ = ["ExportFormat", "EXPORT_FORMATS", "ExportTrack", "read_trajectory", "gps_to_utc",
           "write_kml", "write_gpx", "write_nmea", "write_pos", "write_export", "parse_formats",
           "NMEA_FIX_QUALITY", "RTKLIB_Q"]

logger = logging.getLogger(__name__)


class ExportFormat(str, Enum):
    """One output format; the value is also the file suffix."""

    KML = "kml"
    GPX = "gpx"
    NMEA = "nmea"
    POS = "pos"


EXPORT_FORMATS = tuple(f.value for f in ExportFormat)

_GPS_EPOCH = np.datetime64("1980-01-06T00:00:00", "ms")
_KNOTS_PER_MPS = 3600.0 / 1852.0

#: ``status`` of a trajectory row (fgo.run.EPOCH_STATUS) -> GGA fix quality: 1 a GNSS fix
#: (single-point or smoothed with this epoch's satellites), 6 estimated (dead reckoning: the
#: smoother's state without this epoch's satellites). fgo-spp writes no status: its rows are "spp".
NMEA_FIX_QUALITY = {"fgo": 1, "spp": 1, "restart": 1, "predicted": 6, "reset": 6}
#: The same for RTKLIB's Q column: 5 single, 7 dead reckoning (RTKLIB's SOLQ_SINGLE, SOLQ_DR).
RTKLIB_Q = {"fgo": 5, "spp": 5, "restart": 5, "predicted": 7, "reset": 7}
# Rows that carry no position of their own.
_SKIPPED_STATUS = ("none", "duplicate")


@dataclass(frozen=True)
class ExportTrack:
    """The rows of a trajectory that have a position, strictly increasing in time.

    Attributes
    ----------
    t_gps_s : (N,) seconds since 1980-01-06 (GPS time).
    p_ecef_m : (N, 3) ECEF position, m.
    lat_deg, lon_deg, h_m : (N,) WGS-84 geodetic position (h above the ellipsoid), from
        ``p_ecef_m`` when the CSV has ECEF columns (they carry 0.1 mm; its lat/lon carry ~1 mm).
    status : (N,) per-row status (see :data:`NMEA_FIX_QUALITY`).
    n_sats : (N,) satellites used, -1 where unknown.
    v_enu_mps : (N, 3) velocity in the local ENU frame at each position, NaN where unknown.
    sd_enu_m : (N, 3) position standard deviations east/north/up, NaN where unknown.
    source : the CSV read.
    n_rows : rows in the CSV (with and without a position).
    """

    t_gps_s: NDArray[np.float64]
    p_ecef_m: NDArray[np.float64]
    lat_deg: NDArray[np.float64]
    lon_deg: NDArray[np.float64]
    h_m: NDArray[np.float64]
    status: NDArray[np.str_]
    n_sats: NDArray[np.int64]
    v_enu_mps: NDArray[np.float64]
    sd_enu_m: NDArray[np.float64]
    source: Path
    n_rows: int

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])


# --------------------------------------------------------------------------- reading

def _resolve_csv(path: Path) -> Path:
    path = Path(path)
    if path.is_dir():
        csv_path = path / "trajectory.csv"
        if not csv_path.is_file():
            raise InputError(f"{path}: no trajectory.csv in this folder (an fgo-run or fgo-spp output folder expected)")
        return csv_path
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    return path


def _floats(path: Path, name: str, cells: NDArray[np.str_], line_nos: NDArray[np.int64]) -> NDArray[np.float64]:
    """A column of text cells (N,) -> floats, empty cells NaN; InputError naming the first bad line."""
    stripped = np.char.strip(cells)
    filled = np.where(stripped == "", "nan", stripped)
    try:
        return filled.astype(np.float64)
    except ValueError:
        for i, c in enumerate(filled):
            try:
                float(c)
            except ValueError:
                raise InputError(f"{path}:{line_nos[i]}: column {name}: {c!r} is not a number") from None
        raise  # pragma: no cover - astype and float() agree on what a number is


def read_trajectory(path: Path) -> ExportTrack:
    """Read an ``fgo-run``/``fgo-spp`` ``trajectory.csv`` (or the folder holding it).

    Parameters
    ----------
    path : the CSV, or an output folder with ``trajectory.csv`` in it.

    Returns
    -------
    ExportTrack of the rows with a position (see the module doc for what is left out).

    Raises
    ------
    InputError : missing file, no header, no time or position columns, cells that are not
        numbers, latitudes/longitudes out of range, time going backwards, no row with a position.
    """
    csv_path = _resolve_csv(path)
    try:
        with open(csv_path, newline="") as f:
            rows = list(csv.reader(f))
    except UnicodeDecodeError:
        raise InputError(f"{csv_path}: not a text CSV file") from None
    except OSError as err:
        raise InputError(f"{csv_path}: cannot read: {err.strerror or err}") from None
    if not rows:
        raise InputError(f"{csv_path}: empty file (a trajectory.csv with a header expected)")
    header = [h.strip() for h in rows[0]]
    numbered = [(n, r) for n, r in enumerate(rows[1:], start=2) if any(c.strip() for c in r)]
    line_nos = np.array([n for n, _ in numbered], dtype=np.int64)
    body = [r for _, r in numbered]
    has_ecef = all(c in header for c in ("x_ecef_m", "y_ecef_m", "z_ecef_m"))
    has_llh = all(c in header for c in ("lat_deg", "lon_deg", "h_m"))
    missing = [c for c in ("gps_week", "gps_tow_s") if c not in header]
    if missing or not (has_ecef or has_llh):
        need = missing + ([] if has_ecef or has_llh else ["x_ecef_m,y_ecef_m,z_ecef_m or lat_deg,lon_deg,h_m"])
        raise InputError(f"{csv_path}: not a trajectory CSV: no column {', '.join(need)} in the header")
    bad = [i for i, r in enumerate(body) if len(r) != len(header)]
    if bad:
        raise InputError(f"{csv_path}:{line_nos[bad[0]]}: {len(body[bad[0]])} cells, the header has {len(header)}")
    table = np.array(body, dtype=str).reshape(len(body), len(header))
    col = {name: table[:, j] for j, name in enumerate(header)}

    def num(name: str) -> NDArray[np.float64]:
        return _floats(csv_path, name, col[name], line_nos)

    t = num("gps_week") * SECONDS_PER_WEEK + num("gps_tow_s")
    if has_ecef:
        p = np.column_stack([num("x_ecef_m"), num("y_ecef_m"), num("z_ecef_m")])
    else:
        lat, lon, h = num("lat_deg"), num("lon_deg"), num("h_m")
        out = np.flatnonzero((np.abs(lat) > 90.0) | (np.abs(lon) > 180.0))
        if len(out):
            raise InputError(f"{csv_path}:{line_nos[out[0]]}: latitude/longitude out of range (degrees expected)")
        p = np.column_stack(pymap3d.geodetic2ecef(lat, lon, h))
    status_col = "status" if "status" in col else "source" if "source" in col else None
    status = np.char.strip(col[status_col]) if status_col else np.full(len(body), "spp")
    keep = np.isfinite(t) & np.all(np.isfinite(p), axis=1) & ~np.isin(status, _SKIPPED_STATUS)
    idx = np.flatnonzero(keep)
    if not len(idx):
        raise InputError(f"{csv_path}: no row has a position ({len(body)} rows)")
    dt_s = np.diff(t[idx])
    if np.any(dt_s < 0):
        i = idx[np.flatnonzero(dt_s < 0)[0] + 1]
        raise InputError(f"{csv_path}:{line_nos[i]}: time goes backwards; trajectory rows must be in time order")
    # An epoch repeated under another status: the first copy stands for it (formats need one per time).
    idx = idx[np.concatenate([[True], dt_s > 0])]
    p = p[idx]
    lat, lon, h = (np.asarray(a, np.float64) for a in pymap3d.ecef2geodetic(p[:, 0], p[:, 1], p[:, 2]))
    if has_llh and not has_ecef:  # keep the file's own geodetic values rather than a round trip
        lat, lon, h = num("lat_deg")[idx], num("lon_deg")[idx], num("h_m")[idx]
    far = np.flatnonzero((h < H_MIN_M) | (h > H_MAX_M))
    if len(far):  # e.g. ECEF in km, or zeros: a viewer would draw nonsense
        raise InputError(f"{csv_path}:{line_nos[idx[far[0]]]}: position {h[far[0]] / 1000:.1f} km from the "
                         f"Earth's surface (ECEF metres / heights in metres expected)")
    unknown = sorted(set(status[idx]) - set(NMEA_FIX_QUALITY))
    if unknown:
        raise InputError(f"{csv_path}: unknown {status_col} value(s) {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(NMEA_FIX_QUALITY)}")

    sats_col = next((c for c in ("n_kept", "n_used") if c in col), None)
    n_sats = np.full(len(idx), -1, np.int64)
    if sats_col:
        s = num(sats_col)[idx]
        n_sats = np.where(np.isfinite(s), np.nan_to_num(s), -1).astype(np.int64)
    v_enu = np.full((len(idx), 3), np.nan)
    if all(c in col for c in ("ve_mps", "vn_mps", "vu_mps")):
        v_enu = np.column_stack([num("ve_mps")[idx], num("vn_mps")[idx], num("vu_mps")[idx]])
    elif all(c in col for c in ("vx_ecef_mps", "vy_ecef_mps", "vz_ecef_mps")):
        ve, vn, vu = pymap3d.uvw2enu(num("vx_ecef_mps")[idx], num("vy_ecef_mps")[idx], num("vz_ecef_mps")[idx],
                                     lat, lon)
        v_enu = np.column_stack([ve, vn, vu])
    sd = np.full((len(idx), 3), np.nan)
    for names in (("sde_m", "sdn_m", "sdu_m"), ("sde", "sdn", "sdu")):
        if all(c in col for c in names):
            sd = np.column_stack([num(c)[idx] for c in names])
            break
    return ExportTrack(t_gps_s=t[idx], p_ecef_m=p, lat_deg=lat, lon_deg=lon, h_m=h, status=status[idx],
                       n_sats=n_sats, v_enu_mps=v_enu, sd_enu_m=sd, source=csv_path, n_rows=len(body))


# --------------------------------------------------------------------------- time

def gps_to_utc(t_gps_s: NDArray[np.float64]) -> NDArray[np.datetime64]:
    """GPS seconds (N,) -> UTC instants (N,) as ``datetime64[ms]`` (rounded to 1 ms).

    GPS − UTC is looked up at the UTC date (the table is by UTC day); the first look-up at
    the GPS instant can be one leap second off only within seconds of a leap, so it is
    repeated at the UTC instant it gives.
    """
    t_ms = np.round(np.asarray(t_gps_s, np.float64) * 1000.0).astype(np.int64)
    gps = _GPS_EPOCH + t_ms.astype("timedelta64[ms]")
    leap_s = gps_minus_utc_s(gps)
    leap_s = gps_minus_utc_s(gps - (leap_s * 1000).astype("timedelta64[ms]"))
    return gps - (leap_s * 1000).astype("timedelta64[ms]")


def _gpst(t_gps_s: NDArray[np.float64]) -> NDArray[np.datetime64]:
    """GPS seconds -> GPS time as a calendar ``datetime64[ms]`` (no leap seconds: GPST)."""
    return _GPS_EPOCH + np.round(np.asarray(t_gps_s) * 1000.0).astype(np.int64).astype("timedelta64[ms]")


def _iso(t: NDArray[np.datetime64]) -> NDArray[np.str_]:
    """``YYYY-MM-DDTHH:MM:SS.sss`` per instant."""
    return np.datetime_as_string(t.astype("datetime64[ms]"), unit="ms")


# --------------------------------------------------------------------------- formats

_HEIGHT_NOTE = ("Heights are WGS-84 ellipsoidal (no geoid model applied), not above mean sea level: "
                "a viewer that takes them as sea-level heights draws the track higher by the geoid "
                "undulation N.")


def write_kml(track: ExportTrack, path: Path, *, name: str, points: bool = False) -> None:
    """A KML document: one LineString (altitude mode absolute) and, with ``points``, a folder
    of one time-stamped Point per epoch (UTC), made with simplekml.

    KML coordinates are ``lon,lat,alt``; ``alt`` here is the ellipsoidal height (module doc).
    """
    import simplekml

    lon = np.round(track.lon_deg, 9).tolist()
    lat = np.round(track.lat_deg, 9).tolist()
    h = np.round(track.h_m, 4).tolist()
    kml = simplekml.Kml(name=name)
    kml.document.description = f"{len(track)} epochs from {track.source.name}. {_HEIGHT_NOTE}"
    line = kml.newlinestring(name=name, coords=list(zip(lon, lat, h)))
    line.altitudemode = simplekml.AltitudeMode.absolute
    line.style.linestyle.width = 3
    line.style.linestyle.color = simplekml.Color.red
    if points:
        folder = kml.newfolder(name="epochs")
        when = [w + "Z" for w in _iso(gps_to_utc(track.t_gps_s))]
        _, tow = divmod(track.t_gps_s, SECONDS_PER_WEEK)
        for i in range(len(track)):
            pt = folder.newpoint(name=f"{tow[i]:.3f}", coords=[(lon[i], lat[i], h[i])])
            pt.altitudemode = simplekml.AltitudeMode.absolute
            pt.timestamp.when = when[i]
            pt.description = f"status {track.status[i]}; GPS time of week {tow[i]:.3f} s"
    Path(path).write_text(kml.kml(), encoding="utf-8")


def write_gpx(track: ExportTrack, path: Path, *, name: str) -> None:
    """A GPX 1.1 file with one track of one segment (UTC times), made with gpxpy.

    ``ele`` holds the ellipsoidal height (the description says so); ``sat`` the satellites
    used and ``fix`` 3d on GNSS epochs (GPX has no value for dead reckoning: left out there).
    """
    import gpxpy.gpx

    gpx = gpxpy.gpx.GPX()
    gpx.creator = "fgo-export (fgo toolkit)"
    gpx.name = name
    gpx.description = f"{len(track)} epochs from {track.source.name}. GPX ele: {_HEIGHT_NOTE}"
    trk = gpxpy.gpx.GPXTrack(name=name, description=_HEIGHT_NOTE)
    seg = gpxpy.gpx.GPXTrackSegment()
    trk.segments.append(seg)
    gpx.tracks.append(trk)
    utc = gps_to_utc(track.t_gps_s).astype(object)  # datetime.datetime, naive UTC
    lat = np.round(track.lat_deg, 9).tolist()
    lon = np.round(track.lon_deg, 9).tolist()
    h = np.round(track.h_m, 4).tolist()
    for i in range(len(track)):
        pt = gpxpy.gpx.GPXTrackPoint(lat[i], lon[i], elevation=h[i], time=utc[i].replace(tzinfo=dt.timezone.utc))
        if track.n_sats[i] >= 0:
            pt.satellites = int(track.n_sats[i])
        if NMEA_FIX_QUALITY[track.status[i]] == 1:
            pt.type_of_gpx_fix = "3d"
        seg.points.append(pt)
    Path(path).write_text(gpx.to_xml(version="1.1"), encoding="utf-8")


def _nmea_angle(value_deg: NDArray[np.float64], deg_digits: int, pos: str, neg: str
                ) -> tuple[list[str], NDArray[np.str_]]:
    """Degrees (N,) -> NMEA ``(d)ddmm.mmmmmmm`` texts and hemisphere letters; minutes to 1e-7
    (0.19 mm of latitude), carried into the degrees when they round up to 60."""
    a = np.abs(value_deg)
    deg = np.floor(a)
    minutes = np.round((a - deg) * 60.0, 7)
    carry = minutes >= 60.0
    deg = deg + carry
    minutes = np.where(carry, minutes - 60.0, minutes)
    text = [f"{int(d):0{deg_digits}d}{m:010.7f}" for d, m in zip(deg, minutes)]
    return text, np.where(value_deg < 0, neg, pos)


def write_nmea(track: ExportTrack, path: Path) -> None:
    """NMEA 0183 text: per epoch a GGA and an RMC sentence (talker GN), made by pynmea2.

    GGA: UTC ``hhmmss.sss``, position, fix quality from the status (:data:`NMEA_FIX_QUALITY`),
    satellites used, no HDOP, altitude = ellipsoidal height with geoid separation 0.
    RMC: status A, speed over ground (knots) and course (deg from true north) from the ENU
    velocity where known (empty fields otherwise), date ``ddmmyy``, mode A (autonomous GNSS)
    or E (estimated, dead reckoning).
    """
    import pynmea2

    utc = _iso(gps_to_utc(track.t_gps_s))
    hms = [f"{u[11:13]}{u[14:16]}{u[17:23]}" for u in utc]
    ddmmyy = [f"{u[8:10]}{u[5:7]}{u[2:4]}" for u in utc]
    lat_txt, lat_dir = _nmea_angle(track.lat_deg, 2, "N", "S")
    lon_txt, lon_dir = _nmea_angle(track.lon_deg, 3, "E", "W")
    ve, vn = track.v_enu_mps[:, 0], track.v_enu_mps[:, 1]
    speed_kn = np.hypot(ve, vn) * _KNOTS_PER_MPS
    course_deg = np.mod(np.rad2deg(np.arctan2(ve, vn)), 360.0)
    lines = []
    for i in range(len(track)):
        quality = NMEA_FIX_QUALITY[track.status[i]]
        sats = f"{track.n_sats[i]:02d}" if track.n_sats[i] >= 0 else ""
        gga = pynmea2.GGA("GN", "GGA", (hms[i], lat_txt[i], str(lat_dir[i]), lon_txt[i], str(lon_dir[i]),
                                        str(quality), sats, "", f"{track.h_m[i]:.4f}", "M", "0.0", "M", "", ""))
        has_v = np.isfinite(speed_kn[i])
        rmc = pynmea2.RMC("GN", "RMC", (hms[i], "A", lat_txt[i], str(lat_dir[i]), lon_txt[i], str(lon_dir[i]),
                                        f"{speed_kn[i]:.3f}" if has_v else "",
                                        f"{course_deg[i]:.2f}" if has_v else "", ddmmyy[i], "", "",
                                        "A" if quality == 1 else "E"))
        lines += [str(gga), str(rmc)]
    Path(path).write_text("\r\n".join(lines) + "\r\n", encoding="ascii")  # NMEA 0183 ends lines CR LF


def write_pos(track: ExportTrack, path: Path) -> None:
    """RTKLIB ``.pos`` (GPST ``YYYY/MM/DD HH:MM:SS.SSS``, lat/lon deg, ellipsoidal height m, Q, ns,
    sdn/sde/sdu/sdne/sdeu/sdun m, age s, ratio) as RTKLIB's ``outsol`` writes it; velocities
    ``vn ve vu`` (and zero sigmas) when every row has one. Sigmas not in the input are 0, as
    RTKLIB writes for what it did not estimate; age and ratio 0 (no differential solution)."""
    gpst = _iso(_gpst(track.t_gps_s))
    times = [g[:10].replace("-", "/") + " " + g[11:23] for g in gpst]
    q = [RTKLIB_Q[s] for s in track.status]
    ns = np.maximum(track.n_sats, 0)
    sd = np.nan_to_num(np.abs(track.sd_enu_m), nan=0.0)  # E, N, U
    with_v = bool(np.all(np.isfinite(track.v_enu_mps)))
    week = int(track.t_gps_s[0] // SECONDS_PER_WEEK)
    head = [
        "% program   : fgo-export (fgo toolkit)",
        f"% inp file  : {track.source}",
        f"% obs start : {times[0]} GPST (week{week:04d} {track.t_gps_s[0] - week * SECONDS_PER_WEEK:8.1f}s)",
        f"% obs end   : {times[-1]} GPST",
        "% (lat/lon/height=WGS84/ellipsoidal,Q=1:fix,2:float,3:sbas,4:dgps,5:single,6:ppp,7:dr,ns=# of satellites;"
        " sd 0: not estimated)",
        "%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns   sdn(m)   sde(m)   sdu(m)  "
        "sdne(m)  sdeu(m)  sdun(m) age(s)  ratio" + ("    vn(m/s)    ve(m/s)    vu(m/s)      sdvn     sdve"
                                                     "     sdvu    sdvne    sdveu    sdvun" if with_v else ""),
    ]
    body = []
    for i in range(len(track)):
        row = (f"{times[i]} {track.lat_deg[i]:14.9f} {track.lon_deg[i]:14.9f} {track.h_m[i]:10.4f} {q[i]:3d} "
               f"{ns[i]:3d} {sd[i, 1]:8.4f} {sd[i, 0]:8.4f} {sd[i, 2]:8.4f} {0.0:8.4f} {0.0:8.4f} {0.0:8.4f} "
               f"{0.0:6.2f} {0.0:6.1f}")
        if with_v:
            v = track.v_enu_mps[i]
            row += f" {v[1]:10.5f} {v[0]:10.5f} {v[2]:10.5f}" + f" {0.0:8.5f}" * 6
        body.append(row)
    Path(path).write_text("\n".join(head + body) + "\n", encoding="ascii")


def write_export(track: ExportTrack, paths: dict[ExportFormat, Path], *, name: str, kml_points: bool = False) -> None:
    """Write each requested format to its path (the caller chooses paths, e.g. temporaries)."""
    for fmt, p in paths.items():
        if fmt is ExportFormat.KML:
            write_kml(track, p, name=name, points=kml_points)
        elif fmt is ExportFormat.GPX:
            write_gpx(track, p, name=name)
        elif fmt is ExportFormat.NMEA:
            write_nmea(track, p)
        elif fmt is ExportFormat.POS:
            write_pos(track, p)


def parse_formats(text: str) -> tuple[ExportFormat, ...]:
    """``"kml,gpx"`` -> (KML, GPX), in the given order, each once; InputError on an unknown name."""
    names = [s.strip().lower() for s in str(text).split(",") if s.strip()]
    if not names:
        raise InputError(f"--format: one or more of {','.join(EXPORT_FORMATS)} expected, got {text!r}")
    bad = [n for n in names if n not in EXPORT_FORMATS]
    if bad:
        raise InputError(f"--format: unknown format {bad[0]!r} (known: {', '.join(EXPORT_FORMATS)})")
    return tuple(ExportFormat(n) for n in dict.fromkeys(names))

