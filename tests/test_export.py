"""``fgo-export``: KML, GPX, NMEA and RTKLIB ``.pos`` read back by their own libraries.

Two inputs: the ``trajectory.csv`` of ``fgo-spp`` on a simulated 30 s open-sky drive (1 Hz;
2026, GPS − UTC = 18 s), and an ``fgo-run``-style CSV written by the project's own writer for
a car moving at a constant ENU velocity through Berlin on 2016-06-06 (GPS − UTC = 17 s), with
the statuses a smoother run produces (``spp``, ``fgo``, ``predicted``, ``none``, ``duplicate``).
Every export is read back with the format's own library (KML with ``xml.etree`` since
simplekml only writes; ``gpxpy.parse``; ``pynmea2.parse`` with checksums; the project's RTKLIB
reader) and compared with the CSV's ECEF columns (0.1 mm digits): 1 mm in 3-D is the bound,
the formats' digits (1e-9 deg, 1e-7 arc-minutes, 0.1 mm heights) allow ~0.2 mm.
"""

from __future__ import annotations

import csv
import datetime as dt
import xml.etree.ElementTree as ET
from pathlib import Path

import gpxpy
import numpy as np
import pymap3d
import pynmea2
import pytest

from evaluation.export_cli import main as export_main
from gnss_io.trajectory_csv import write_trajectory_csv
from gnss_io.readers.truth import read_truth
from gnss_io.types import SECONDS_PER_WEEK

TOL_M = 1e-3  # 1 millimetre, the bound
TOL_S = 1e-3  # 1 millisecond (NMEA/GPX/KML/.pos times carry milliseconds)
KML_NS = {"k": "http://www.opengis.net/kml/2.2"}
GPS_EPOCH = dt.datetime(1980, 1, 6, tzinfo=dt.timezone.utc)

# The hand-made drive: 3 m/s east, 4 m/s north (5 m/s, course 36.87 deg), 1 Hz from
# GPS week 1900, tow 126641.7 = 2016-06-06 11:10:41.7 GPST (the Berlin drive's first epoch).
V_ENU_MPS = np.array([3.0, 4.0, 0.0])
ORIGIN_LLH = (52.50948, 13.37573, 75.0)
STATUS = ["spp", "spp", "fgo", "fgo", "predicted", "none", "fgo", "duplicate", "fgo", "fgo"]


def _csv_columns(path: Path) -> dict[str, np.ndarray]:
    """The CSV's columns as text (read here with the csv module, not with evaluation.export)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


def _reference(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """GPS seconds (N,) and ECEF (N, 3) of the rows that should be exported."""
    c = _csv_columns(path)
    has_p = c["x_ecef_m"] != ""
    keep = has_p & (c["status"] != "duplicate") if "status" in c else has_p
    t = c["gps_week"][keep].astype(float) * SECONDS_PER_WEEK + c["gps_tow_s"][keep].astype(float)
    p = np.column_stack([c[k][keep].astype(float) for k in ("x_ecef_m", "y_ecef_m", "z_ecef_m")])
    return t, p


def _dist_m(lat_deg, lon_deg, h_m, p_ecef_m) -> np.ndarray:
    """3-D distance (N,) between geodetic points read back and the reference ECEF points."""
    back = np.column_stack(pymap3d.geodetic2ecef(np.asarray(lat_deg, float), np.asarray(lon_deg, float),
                                                 np.asarray(h_m, float)))
    return np.linalg.norm(back - p_ecef_m, axis=1)


def _utc_as_gps_s(t: dt.datetime, leap_s: int) -> float:
    return (t - GPS_EPOCH).total_seconds() + leap_s


@pytest.fixture(scope="module")
def spp_run(tmp_path_factory) -> Path:
    """fgo-spp on a simulated 30 s open-sky drive at 1 Hz, exported to every format."""
    from gnss_io.cli import spp_main
    from gnss_io.log import write_log
    from gnss_io.sim.scenario import SimConfig, simulate

    root = tmp_path_factory.mktemp("export_spp")
    write_log(root / "sim.mcap", simulate(SimConfig(preset="open_sky", duration_s=30.0, seed=13, rate_hz=1.0)).log)
    assert spp_main([str(root / "sim.mcap"), "--out", str(root / "spp")]) == 0
    assert export_main([str(root / "spp"), "--kml-points"]) == 0
    return root / "spp"


@pytest.fixture(scope="module")
def fgo_like_run(tmp_path_factory) -> Path:
    """An fgo-run-style trajectory.csv (constant velocity, every status), exported."""
    folder = tmp_path_factory.mktemp("export_fgo") / "run"
    folder.mkdir()
    n = len(STATUS)
    t = 1900 * SECONDS_PER_WEEK + 126641.7 + np.arange(n, dtype=float)
    t[7] = t[6]  # the duplicate repeats the previous epoch's time
    e, nn, u = (V_ENU_MPS[:, None] * (t - t[0])).reshape(3, n)
    p = np.column_stack(pymap3d.enu2ecef(e, nn, u, *ORIGIN_LLH))
    p[5] = np.nan  # "none": no estimate, empty cells
    p[7] = p[6]
    v = np.tile(V_ENU_MPS, (n, 1))
    v[5] = np.nan
    extra = {"source": np.array(["spp", "spp"] + ["fgo"] * (n - 2)), "status": np.array(STATUS),
             "ve_mps": v[:, 0], "vn_mps": v[:, 1], "vu_mps": v[:, 2],
             "n_kept": np.arange(n) + 5, "sde_m": np.full(n, 0.25), "sdn_m": np.full(n, 0.5), "sdu_m": np.full(n, 1.5)}
    write_trajectory_csv(folder / "trajectory.csv", t, p, extra=extra)
    assert export_main([str(folder), "--out", str(folder / "exports")]) == 0
    return folder


# --------------------------------------------------------------------------- positions and times

def test_kml_linestring_and_points_read_back_within_1mm(spp_run):
    t, p = _reference(spp_run / "trajectory.csv")
    root = ET.parse(spp_run / "trajectory.kml").getroot()
    line = root.find(".//k:LineString", KML_NS)
    assert line.find("k:altitudeMode", KML_NS).text == "absolute"
    lon, lat, h = np.array([c.split(",") for c in line.find("k:coordinates", KML_NS).text.split()], float).T
    assert len(lat) == len(t)
    assert _dist_m(lat, lon, h, p).max() < TOL_M
    whens = [dt.datetime.fromisoformat(w.text) for w in root.iterfind(".//k:TimeStamp/k:when", KML_NS)]
    assert np.abs(np.array([_utc_as_gps_s(w, 18) for w in whens]) - t).max() < TOL_S


def test_gpx_one_segment_reads_back_within_1mm(spp_run):
    t, p = _reference(spp_run / "trajectory.csv")
    gpx = gpxpy.parse((spp_run / "trajectory.gpx").read_text())
    assert gpx.version == "1.1" and len(gpx.tracks) == 1 and len(gpx.tracks[0].segments) == 1
    assert "ellipsoidal" in gpx.description
    pts = gpx.tracks[0].segments[0].points
    d = _dist_m([q.latitude for q in pts], [q.longitude for q in pts], [q.elevation for q in pts], p)
    assert len(pts) == len(t) and d.max() < TOL_M
    assert np.abs(np.array([_utc_as_gps_s(q.time, 18) for q in pts]) - t).max() < TOL_S


def test_nmea_gga_positions_within_1mm_and_utc_to_1ms(spp_run):
    t, p = _reference(spp_run / "trajectory.csv")
    msgs = [pynmea2.parse(ln, check=True) for ln in (spp_run / "trajectory.nmea").read_text().splitlines()]
    gga = [m for m in msgs if m.sentence_type == "GGA"]
    rmc = [m for m in msgs if m.sentence_type == "RMC"]
    assert len(gga) == len(rmc) == len(t)
    d = _dist_m([m.latitude for m in gga], [m.longitude for m in gga],
                [m.altitude + float(m.geo_sep) for m in gga], p)
    assert d.max() < TOL_M
    assert {m.gps_qual for m in gga} == {1}
    assert np.abs(np.array([_utc_as_gps_s(m.datetime, 18) for m in rmc]) - t).max() < TOL_S
    # GGA carries the time of day only: it must be the RMC's
    assert [m.timestamp for m in gga] == [m.timestamp for m in rmc]


def test_nmea_rmc_speed_from_the_spp_velocity(spp_run):
    c = _csv_columns(spp_run / "trajectory.csv")
    v = np.column_stack([c[k].astype(float) for k in ("vx_ecef_mps", "vy_ecef_mps", "vz_ecef_mps")])
    lat, lon = c["lat_deg"].astype(float), c["lon_deg"].astype(float)
    ve, vn, _ = pymap3d.uvw2enu(v[:, 0], v[:, 1], v[:, 2], lat, lon)
    rmc = [m for m in map(pynmea2.parse, (spp_run / "trajectory.nmea").read_text().splitlines())
           if m.sentence_type == "RMC"]
    speed_kn = np.array([m.spd_over_grnd for m in rmc])
    # written with 0.001 kn (0.5 mm/s) digits
    assert np.abs(speed_kn - np.hypot(ve, vn) * 3600 / 1852).max() < 1e-3


def test_rtklib_pos_reads_back_through_the_project_reader(spp_run):
    t, p = _reference(spp_run / "trajectory.csv")
    truth = read_truth(spp_run / "trajectory.pos", fmt="rtklib")
    assert len(truth) == len(t)
    assert np.abs(truth.t_gps_s - t).max() < TOL_S
    assert np.linalg.norm(truth.p_ecef_m - p, axis=1).max() < TOL_M


def test_pos_header_is_rtklib_layout(spp_run):
    lines = (spp_run / "trajectory.pos").read_text().splitlines()
    col = [ln for ln in lines if ln.startswith("%")][-1].split()
    assert col[1:16] == ["GPST", "latitude(deg)", "longitude(deg)", "height(m)", "Q", "ns", "sdn(m)", "sde(m)",
                         "sdu(m)", "sdne(m)", "sdeu(m)", "sdun(m)", "age(s)", "ratio", "vn(m/s)"]
    first = next(ln for ln in lines if not ln.startswith("%")).split()
    dt.datetime.strptime(f"{first[0]} {first[1]}", "%Y/%m/%d %H:%M:%S.%f")  # GPST YYYY/MM/DD HH:MM:SS.SSS
    assert first[1].count(".") == 1 and len(first[1].split(".")[1]) == 3


# --------------------------------------------------------------------------- fgo-run statuses

def test_rows_without_position_and_repeats_are_left_out_everywhere(fgo_like_run):
    t, p = _reference(fgo_like_run / "trajectory.csv")
    assert len(t) == len(STATUS) - 2
    out = fgo_like_run / "exports"
    kml = ET.parse(out / "trajectory.kml").getroot().find(".//k:LineString/k:coordinates", KML_NS).text.split()
    gpx = gpxpy.parse((out / "trajectory.gpx").read_text()).tracks[0].segments[0].points
    nmea = (out / "trajectory.nmea").read_text().splitlines()
    pos = read_truth(out / "trajectory.pos", fmt="rtklib")
    assert (len(kml), len(gpx), len(nmea) // 2, len(pos)) == (len(t),) * 4
    assert np.linalg.norm(pos.p_ecef_m - p, axis=1).max() < TOL_M


def test_nmea_utc_uses_the_leap_seconds_of_2016(fgo_like_run):
    rmc = [m for m in map(pynmea2.parse, (fgo_like_run / "exports" / "trajectory.nmea").read_text().splitlines())
           if m.sentence_type == "RMC"]
    # 2016-06-06 11:10:41.7 GPST; GPS - UTC = 17 s from 2015-07-01 to 2016-12-31 (IERS Bulletin C)
    assert rmc[0].datetime == dt.datetime(2016, 6, 6, 11, 10, 24, 700000, tzinfo=dt.timezone.utc)


def test_nmea_fix_quality_and_rmc_mode_follow_the_status(fgo_like_run):
    msgs = [pynmea2.parse(ln) for ln in (fgo_like_run / "exports" / "trajectory.nmea").read_text().splitlines()]
    kept = [s for s in STATUS if s not in ("none", "duplicate")]
    assert [m.gps_qual for m in msgs if m.sentence_type == "GGA"] == [6 if s == "predicted" else 1 for s in kept]
    assert [m.mode_indicator for m in msgs if m.sentence_type == "RMC"] == ["E" if s == "predicted" else "A"
                                                                            for s in kept]


def test_nmea_rmc_speed_and_course_from_the_enu_velocity(fgo_like_run):
    rmc = [m for m in map(pynmea2.parse, (fgo_like_run / "exports" / "trajectory.nmea").read_text().splitlines())
           if m.sentence_type == "RMC"]
    speed_kn = np.array([m.spd_over_grnd for m in rmc])
    course_deg = np.array([m.true_course for m in rmc])
    assert np.abs(speed_kn - 5.0 * 3600 / 1852).max() < 1e-3          # 5 m/s = 9.719 kn
    assert np.abs(course_deg - np.rad2deg(np.arctan2(3.0, 4.0))).max() < 0.01  # 36.87 deg east of north


def test_pos_quality_satellites_and_sigmas(fgo_like_run):
    rows = [ln.split() for ln in (fgo_like_run / "exports" / "trajectory.pos").read_text().splitlines()
            if not ln.startswith("%")]
    kept = [(i, s) for i, s in enumerate(STATUS) if s not in ("none", "duplicate")]
    assert [int(r[5]) for r in rows] == [7 if s == "predicted" else 5 for _, s in kept]
    assert [int(r[6]) for r in rows] == [i + 5 for i, _ in kept]
    assert {(r[7], r[8], r[9]) for r in rows} == {("0.5000", "0.2500", "1.5000")}  # sdn, sde, sdu


# --------------------------------------------------------------------------- command line

def _one_error(capsys, argv: list[str], fragment: str) -> None:
    assert export_main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fgo-export: error:") and fragment in err[0], err


def test_missing_folder_is_one_error_line(tmp_path, capsys):
    _one_error(capsys, [str(tmp_path / "nope")], "no such file or folder")


def test_csv_without_the_columns_is_one_error_line(tmp_path, capsys):
    (tmp_path / "trajectory.csv").write_text("time,value\n1,2\n")
    _one_error(capsys, [str(tmp_path)], "not a trajectory CSV")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trajectory.csv"]


def test_unknown_format_is_one_error_line(fgo_like_run, tmp_path, capsys):
    _one_error(capsys, [str(fgo_like_run), "--format", "kml,shp", "--out", str(tmp_path / "x")], "'shp'")
    assert not (tmp_path / "x").exists()


def test_existing_exports_need_force(fgo_like_run, capsys):
    out = fgo_like_run / "exports"
    before = (out / "trajectory.pos").read_bytes()
    _one_error(capsys, [str(fgo_like_run), "--out", str(out), "--format", "pos"], "--force")
    assert (out / "trajectory.pos").read_bytes() == before
    assert export_main([str(fgo_like_run), "--out", str(out), "--format", "pos", "--force"]) == 0


def test_help_has_examples(capsys):
    with pytest.raises(SystemExit) as exc:
        export_main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and "fgo-export out/berlin_raim" in text and "ellipsoidal" in text


# --------------------------------------------------------------------------- edge cases

# Hemispheres, the equator/meridian signs, and minutes that round up to 60 (a carry into the degrees).
EDGE_LLH = [(-33.856784512, 151.215297123, 39.8),    # S, E
            (40.096691600, -105.147166500, 1601.435),  # N, W
            (-0.000000001, -0.000000001, 0.0),      # just S and W of (0, 0)
            (52.9999999995, 13.9999999995, 75.0)]  # 59.99999997' -> rounds to 60' -> 53 deg 00'


def test_nmea_hemispheres_and_minute_carry_read_back_within_1mm(tmp_path):
    # a CSV with geodetic columns only (no ECEF): the exporter keeps the file's own values
    lines = ["gps_week,gps_tow_s,lat_deg,lon_deg,h_m"]
    lines += [f"2400,{126000 + i}.0,{lat:.10f},{lon:.10f},{h:.4f}" for i, (lat, lon, h) in enumerate(EDGE_LLH)]
    (tmp_path / "trajectory.csv").write_text("\n".join(lines) + "\n")
    assert export_main([str(tmp_path), "--format", "nmea"]) == 0
    gga = [m for m in map(pynmea2.parse, (tmp_path / "trajectory.nmea").read_text().splitlines())
           if m.sentence_type == "GGA"]
    lat, lon, h = np.array(EDGE_LLH).T
    ref = np.column_stack(pymap3d.geodetic2ecef(lat, lon, h))
    assert _dist_m([m.latitude for m in gga], [m.longitude for m in gga], [m.altitude for m in gga], ref).max() < TOL_M
    assert [(m.lat_dir, m.lon_dir) for m in gga] == [("S", "E"), ("N", "W"), ("S", "W"), ("N", "E")]
    assert gga[3].lat == "5300.0000000" and gga[3].lon == "01400.0000000"


@pytest.mark.parametrize("body, fragment", [
    ("2400,126000.0,52.5,x13.4,75.0\n", "is not a number"),
    ("2400,126001.0,52.5,13.4,75.0\n2400,126000.0,52.5,13.4,75.0\n", "time goes backwards"),
    ("2400,126000.0,,,\n", "no row has a position"),
    ("2400,126000.0,95.0,13.4,75.0\n", "out of range"),
    ("2400,126000.0,52.5,13.4\n", "cells, the header has"),
    ("2400,126000.0,52.5,13.4,-6371000.0\n", "km from the Earth's surface"),
])
def test_bad_trajectory_rows_are_one_error_line(tmp_path, capsys, body, fragment):
    (tmp_path / "t.csv").write_text("gps_week,gps_tow_s,lat_deg,lon_deg,h_m\n" + body)
    _one_error(capsys, [str(tmp_path / "t.csv")], fragment)


def test_unknown_status_is_one_error_line(fgo_like_run, tmp_path, capsys):
    text = (fgo_like_run / "trajectory.csv").read_text().replace(",predicted,", ",coasting,")
    (tmp_path / "trajectory.csv").write_text(text)
    _one_error(capsys, [str(tmp_path)], "'coasting'")


# In a child process: pyrtklib's getsol() crashed the interpreter (segmentation fault) on its
# second call here, so the buffer is read through solbuf_t.data instead, and a crash of the
# wrapper must not take pytest down.
_RTKLIB_READSOL = """
import json, sys
import pyrtklib as p
sb = p.solbuf_t()
ok = p.readsol([sys.argv[1]], 1, sb)
d = sb.data
print(json.dumps({"ok": ok, "rows": [list(d[i].rr)[:3] + [d[i].time.time + d[i].time.sec, d[i].stat, d[i].ns]
                                     for i in range(sb.n)]}))
"""


def test_rtklib_itself_reads_the_pos(spp_run):
    """RTKLIB's own ``readsol`` (through pyrtklib, a dev dependency) takes every line."""
    import json
    import subprocess
    import sys

    pytest.importorskip("pyrtklib")
    t, p = _reference(spp_run / "trajectory.csv")
    res = subprocess.run([sys.executable, "-c", _RTKLIB_READSOL, str(spp_run / "trajectory.pos")],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout)
    rows = np.array(got["rows"])
    assert got["ok"] == 1 and len(rows) == len(t)
    assert np.linalg.norm(rows[:, :3] - p, axis=1).max() < TOL_M
    # gtime_t of a GPST .pos counts GPST calendar seconds from 1970-01-01 (no leap seconds)
    gps_epoch_unix_s = (dt.datetime(1980, 1, 6) - dt.datetime(1970, 1, 1)).total_seconds()
    assert np.abs(rows[:, 3] - gps_epoch_unix_s - t).max() < TOL_S
    assert set(rows[:, 4]) == {5} and rows[:, 5].min() >= 4  # Q single; satellites used


def test_every_option_has_help_text():
    from evaluation.export_cli import build_parser

    assert [a.dest for a in build_parser()._actions if not a.help] == []


def test_console_script_exit_code_and_one_line(tmp_path):
    """Through the installed ``fgo-export`` (plumbing.cli_support launcher): the real exit code."""
    import shutil
    import subprocess
    import sys

    exe = shutil.which("fgo-export", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("fgo-export not installed in this environment (pip install -e .)")
    res = subprocess.run([exe, str(tmp_path / "missing")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [f"fgo-export: error: {tmp_path / 'missing'}: no such file or folder"]
