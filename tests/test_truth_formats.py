"""Reference trajectories in the formats real data sets ship, and their validation.

Each format test writes a small file from one known trajectory (lat/lon/h and GPS times chosen
here) and reads it back: the ECEF positions must match pymap3d's conversion of the written numbers
within 1 mm (the files carry 1e-9° ≈ 0.1 mm, or 1e-5" ≈ 0.3 mm in D M S) and the GPS times exactly
(they are written with millisecond decimals that parse to the same doubles).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from plumbing.errors import InputError
from gnss_io.readers.truth import (TruthColumns, detect_truth_format, parse_truth_columns, read_truth,
                                   static_truth)
from gnss_io.types import SECONDS_PER_WEEK

WEEK = 2108
TOW_S = np.array([270149.0, 270149.5, 270150.0, 270151.25])
# Four points spanning the sign cases of D M S: north-east (Hong Kong), south-west, and the
# "-0 D" cases (a latitude/longitude between 0 and -1 degree, whose sign only the text carries).
LAT_DEG = np.array([22.299915404, -33.856784511, -0.512345678, 51.501364001])
LON_DEG = np.array([114.177707462, -70.651265987, -0.127589111, -0.141890120])
H_M = np.array([4.89, 612.3456, -12.5, 35.0])
TOL_M = 1e-3  # 1 mm: far above the files' rounding (<= 0.3 mm), far below any format error


def expected_ecef_m() -> np.ndarray:
    return np.column_stack(pymap3d.geodetic2ecef(LAT_DEG, LON_DEG, H_M))


def t_gps_s() -> np.ndarray:
    return WEEK * SECONDS_PER_WEEK + TOW_S


def dms(deg: float) -> str:
    """Signed ``D M S.sssss`` as Inertial Explorer writes it (sign on the degrees, also for -0)."""
    sign = "-" if deg < 0 else ""
    a = abs(deg)
    d = int(a)
    m = int((a - d) * 60)
    s = (a - d - m / 60) * 3600
    return f"{sign}{d} {m:02d} {s:08.5f}"


def assert_same(truth, t=None) -> None:
    assert len(truth) == len(TOW_S)
    np.testing.assert_array_equal(truth.t_gps_s, t_gps_s() if t is None else t)
    err_m = np.linalg.norm(truth.p_ecef_m - expected_ecef_m(), axis=1)
    assert err_m.max() < TOL_M, err_m


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- formats

def test_csv_with_week_tow_header(tmp_path: Path) -> None:
    rows = "".join(f"{WEEK},{t:.3f},{la:.9f},{lo:.9f},{h:.4f}\n" for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "ref.csv", "week,tow,lat,lon,h\n" + rows)
    assert detect_truth_format(p) == "csv"
    assert_same(read_truth(p))


def test_urbannav_style_header_with_extra_columns(tmp_path: Path) -> None:
    head = "GPS TOW (s),GPS Week,Latitude (deg),Longitude (deg),Ellipsoid Height (m),Roll (deg),Pitch (deg)\n"
    rows = "".join(f"{t:.3f},{WEEK},{la:.9f},{lo:.9f},{h:.4f},0.1,-0.2\n"
                   for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "UrbanNav_gt.csv", head + rows)
    assert detect_truth_format(p) == "csv"
    assert_same(read_truth(p))


def test_headerless_week_tow(tmp_path: Path) -> None:
    rows = "".join(f"{WEEK},{t:.3f},{la:.9f},{lo:.9f},{h:.4f}\n" for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "ref.csv", rows)
    assert detect_truth_format(p) == "week-tow"
    assert_same(read_truth(p))


def test_headerless_tow_tow_takes_the_week_of_the_observations(tmp_path: Path) -> None:
    rows = "".join(f"{t:.3f},{t:.3f},{la:.9f},{lo:.9f},{h:.9f}\n" for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "groundTruth.csv", rows)
    assert detect_truth_format(p) == "tow-tow"
    assert_same(read_truth(p, gps_week=WEEK))
    with pytest.raises(InputError, match="GPS week is unknown"):
        read_truth(p)


def test_inertial_explorer_export_dms(tmp_path: Path) -> None:
    # The SPAN-CPT / Inertial Explorer layout of UrbanNav's references: free header lines, the
    # names line with "Lat(D M S)", a units line, rows with D M S triples and more columns after.
    head = ("Project:     urban_drive\n"
            "Program:     Inertial Explorer Version 8.90.2008\n"
            "Datum:       WGS84, (processing datum)\n"
            "\n"
            "  UTCTime   Week     GPSTime    Lat(D M S)         Lon(D M S)          H-Ell   VelBdyX   Q\n"
            "    (sec) (weeks)      (sec)   (+/-D M S)         (+/-D M S)            (m)     (m/s)\n")
    rows = "".join(f"{t - 18:.3f} {WEEK} {t:.3f} {dms(la)} {dms(lo)} {h:.4f} 0.012 1\n"
                   for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "UrbanNav_TST_GT_raw.txt", head + rows)
    assert detect_truth_format(p) == "inertial-explorer"
    assert_same(read_truth(p))


def test_inertial_explorer_corrtime_date_layout(tmp_path: Path) -> None:
    # IE 8.x "CorrTime Date Latitude Longitude H-Ell" export: no Week column, the week comes from
    # the date (M/D/YYYY); 2020-06-03 is in GPS week 2108.
    head = ("\nProject:     rover\nProgram:     Inertial Explorer Version 8.30.0623\n\n"
            " CorrTime       Date         Latitude        Longitude        H-Ell        Heading\n"
            "    (sec)      (MDY)       (+/-D M S)       (+/-D M S)          (m)          (Deg)\n")
    rows = "".join(f"{t:.3f}  6/03/2020  {dms(la)} {dms(lo)} {h:.4f} 51.2305580000\n"
                   for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "rover.txt", head + rows)
    assert_same(read_truth(p))


def test_inertial_explorer_hemisphere_letters(tmp_path: Path) -> None:
    # (a blank line and a rule between the names and the rows, as some exports have)
    head = "Week GPSTime Lat(D M S) Lon(D M S) H-Ell\n\n-----  --------  ----------  ---------- -----\n"
    lines = []
    for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M):
        la_t, lo_t = dms(abs(la)), dms(abs(lo))
        # separate letter after the latitude, glued to the seconds of the longitude
        lines.append(f"{WEEK} {t:.3f} {la_t} {'S' if la < 0 else 'N'} {lo_t}{'W' if lo < 0 else 'E'} {h:.4f}\n")
    p = write(tmp_path, "ie.txt", head + "".join(lines))
    assert_same(read_truth(p))


def test_explicit_columns_dms_semicolon(tmp_path: Path) -> None:
    # A layout no detector knows: id;lat;lon;tow;h with "D M S" angles in one field each.
    rows = "".join(f"{i};{dms(la)};{dms(lo)};{t:.3f};{h:.4f}\n"
                   for i, (t, la, lo, h) in enumerate(zip(TOW_S, LAT_DEG, LON_DEG, H_M)))
    p = write(tmp_path, "ref.txt", "id;lat;lon;tow;h\n" + rows)
    cols = parse_truth_columns("tow=3,lat=1,lon=2,h=4", angle_unit="dms", delimiter=";")
    assert cols == TruthColumns(tow_col=3, lat_col=1, lon_col=2, h_col=4, angle_unit="dms", delimiter=";")
    assert_same(read_truth(p, columns=cols, gps_week=WEEK))


def test_explicit_columns_whitespace_dms_spans_three_fields(tmp_path: Path) -> None:
    rows = "".join(f"{WEEK} {t:.3f} {dms(la)} {dms(lo)} {h:.4f}\n"
                   for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "ref.txt", rows)
    cols = parse_truth_columns("week=0,tow=1,lat=2,lon=5,h=8", angle_unit="dms", delimiter="space")
    assert_same(read_truth(p, fmt="columns", columns=cols))


def test_librsf_and_rtklib_pos(tmp_path: Path) -> None:
    t0 = TOW_S[0]
    p_ecef = expected_ecef_m()
    lib = "".join(f"point3 {t - t0:.3f} {x:.4f} {y:.4f} {z:.4f} 0 0 0 0 0 0 0 0 0\n"
                  for t, (x, y, z) in zip(TOW_S, p_ecef))
    p = write(tmp_path, "gt.txt", lib)
    assert detect_truth_format(p) == "librsf"
    assert_same(read_truth(p, gps_week=WEEK, time_offset_s=t0))
    pos = "% program   : RTKLIB\n%  GPST                  latitude(deg) longitude(deg)  height(m)   Q  ns\n" + "".join(
        f"{WEEK} {t:.3f} {la:.9f} {lo:.9f} {h:.4f} 1 12\n" for t, la, lo, h in zip(TOW_S, LAT_DEG, LON_DEG, H_M))
    p = write(tmp_path, "sol.pos", pos)
    assert detect_truth_format(p) == "rtklib"
    assert_same(read_truth(p))


def test_static_point_at_every_epoch() -> None:
    t = t_gps_s()
    truth = static_truth(LAT_DEG[0], LON_DEG[0], H_M[0], t)
    np.testing.assert_array_equal(truth.t_gps_s, t)
    assert np.abs(truth.p_ecef_m - expected_ecef_m()[0]).max() < TOL_M
    with pytest.raises(InputError, match="latitude"):
        static_truth(95.0, 0.0, 0.0, t)
    with pytest.raises(InputError, match="NaN"):
        static_truth(np.nan, 0.0, 0.0, t)


# --------------------------------------------------------------------------- detection

def test_ambiguous_headerless_rows_ask_for_columns(tmp_path: Path) -> None:
    # col0 is integral and small (tow 1000.. s early on a Sunday), col1 a latitude: it could be a
    # week column, but a week does not change every row.
    rows = "".join(f"{1000 + i},{la:.9f},{lo:.9f},{h:.3f},{la:.9f}\n"
                   for i, (la, lo, h) in enumerate(zip(LAT_DEG, LON_DEG, H_M)))
    p = write(tmp_path, "ref.csv", rows)
    with pytest.raises(InputError, match="ambiguous.*--truth-columns"):
        read_truth(p, gps_week=WEEK)


def test_unknown_format_lists_the_accepted_ones(tmp_path: Path) -> None:
    p = write(tmp_path, "ref.txt", "time latitude_rad longitude_rad\n1 0.3 1.9\n")
    accepted = r"unknown reference-trajectory format.*RTKLIB.*Inertial Explorer.*--truth-columns"
    with pytest.raises(InputError, match=accepted):
        read_truth(p)


def test_bad_options() -> None:
    with pytest.raises(InputError, match="missing"):
        parse_truth_columns("tow=0,lat=1")
    with pytest.raises(InputError, match="share a column"):
        parse_truth_columns("tow=0,lat=1,lon=1,h=2")
    with pytest.raises(InputError, match="KEY=INDEX"):
        parse_truth_columns("t=0,lat=1,lon=2,h=3")
    with pytest.raises(InputError, match="--truth-format"):
        read_truth(Path("x"), fmt="kml")


# --------------------------------------------------------------------------- validation

def csv_text(lat=LAT_DEG, h=H_M, tow=TOW_S) -> str:
    return "week,tow,lat,lon,h\n" + "".join(
        f"{WEEK},{t:.3f},{la:.9f},{lo:.9f},{hh:.4f}\n" for t, la, lo, hh in zip(tow, lat, LON_DEG, h))


@pytest.mark.parametrize("case, text, match", [
    ("empty", "", "empty"),
    ("header only", "week,tow,lat,lon,h\n", "no data rows"),
    ("nan", csv_text(h=np.array([4.89, np.nan, 1.0, 2.0])), "height is nan"),
    ("inf", csv_text(lat=np.array([22.3, np.inf, 1.0, 2.0])), "latitude is inf"),
    ("latitude", csv_text(lat=np.array([22.3, 91.0, 1.0, 2.0])), "latitude 91"),
    ("high", csv_text(h=np.array([4.89, 200_000.0, 1.0, 2.0])), "height 200000"),
    ("deep", csv_text(h=np.array([4.89, -2_000.0, 1.0, 2.0])), "height -2000"),
    ("backwards", csv_text(tow=TOW_S[[0, 2, 1, 3]]), "backwards"),
    ("repeat", csv_text(tow=TOW_S[[0, 1, 1, 3]]), "repeats with a different position"),
    ("cut fields", csv_text()[:-20], "cut off"),
    ("cut digits", csv_text()[:-3], "cut off"),
    ("short middle row", csv_text().replace(f",{H_M[1]:.4f}\n", "\n", 1), "fields where"),
    ("text cell", csv_text().replace(f"{LAT_DEG[2]:.9f}", "n/a"), "not a number"),
])
def test_bad_csv_is_refused(tmp_path: Path, case: str, text: str, match: str) -> None:
    p = write(tmp_path, "ref.csv", text)
    with pytest.raises(InputError, match=match):
        read_truth(p)


def test_exact_repeat_is_dropped_with_a_warning(tmp_path: Path, caplog) -> None:
    text = csv_text()
    lines = text.splitlines(keepends=True)
    p = write(tmp_path, "ref.csv", "".join(lines[:3] + [lines[2]] + lines[3:]))
    with caplog.at_level(logging.WARNING):
        assert_same(read_truth(p))
    assert "exact repeats" in caplog.text


def test_librsf_far_from_the_earth_is_refused(tmp_path: Path) -> None:
    p = write(tmp_path, "gt.txt", "point3 0 3785108.1 899901.5 5037234.4\npoint3 0.2 3785106.7 899901.7 50.0\n")
    with pytest.raises(InputError, match="from the Earth's surface"):
        read_truth(p, gps_week=1900)


def test_real_librsf_cut_at_99_percent_is_refused(berlin_dir: Path, tmp_path: Path) -> None:
    # Issue 15: cut at 99 % the file used to give z = 50 m on its last row and an h_rmse of 136 km.
    data = (berlin_dir / "ground_truth_librsf.txt").read_bytes()
    p = tmp_path / "gt.txt"
    for frac in (0.99, 0.995, 0.999):
        p.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(InputError, match="cut off"):
            read_truth(p, time_offset_s=126641.7, gps_week=1900)
    # Any cut inside the last record's 13 numbers is refused; one in its trailing blanks is a
    # complete record and reads like the whole file.
    start = data.rstrip().rindex(b"\n") + 1
    end_of_numbers = len(data.rstrip())
    for end in range(start + 1, end_of_numbers):
        p.write_bytes(data[:end])
        with pytest.raises(InputError, match="cut off"):
            read_truth(p, time_offset_s=126641.7, gps_week=1900)
    p.write_bytes(data[:end_of_numbers])
    whole = read_truth(berlin_dir / "ground_truth_librsf.txt", time_offset_s=126641.7, gps_week=1900)
    np.testing.assert_array_equal(read_truth(p, time_offset_s=126641.7, gps_week=1900).p_ecef_m, whole.p_ecef_m)


def test_inertial_explorer_header_only(tmp_path: Path) -> None:
    p = write(tmp_path, "ie.txt", "Program: Inertial Explorer\nWeek GPSTime Lat(D M S) Lon(D M S) H-Ell\n")
    with pytest.raises(InputError, match="no data rows"):
        read_truth(p)


def test_inertial_explorer_bad_minutes(tmp_path: Path) -> None:
    p = write(tmp_path, "ie.txt", f"Week GPSTime Lat(D M S) Lon(D M S) H-Ell\n{WEEK} 1.0 22 61 0.0 114 10 0.0 5.0\n")
    with pytest.raises(InputError, match="not D M S"):
        read_truth(p)


# --------------------------------------------------------------------------- real data

@pytest.fixture(scope="module")
def hk_dir(shared_data: Path) -> Path:
    d = shared_data / "hk_tst_static_2020"
    if not (d / "groundTruth_TST.csv").is_file():
        pytest.skip("hk_tst_static_2020 not in the shared data")
    return d


def test_real_hk_ground_truth(hk_dir: Path) -> None:
    truth = read_truth(hk_dir / "groundTruth_TST.csv", gps_week=2108)
    assert len(truth) == 157
    tow = truth.t_gps_s - 2108 * SECONDS_PER_WEEK
    assert (tow[0], tow[-1]) == (270149.0, 270305.0)
    point = np.array(pymap3d.geodetic2ecef(22.299915404, 114.177707462, 4.89))
    assert np.abs(truth.p_ecef_m - point).max() < TOL_M


def test_truth_static_through_fgo_convert(hk_dir: Path, tmp_path: Path) -> None:
    from gnss_io.cli import convert_main
    from gnss_io.log import read_log

    # The first 40 epochs of the HK observations keep the conversion short.
    obs = tmp_path / "hk40.obs"
    with open(hk_dir / "2020_06_03_TST_03.obs") as src, open(obs, "w") as dst:
        n = 0
        for line in src:
            n += line.startswith(">")
            if n > 40:
                break
            dst.write(line)
    out = tmp_path / "hk.mcap"
    navs = [str(hk_dir / f"hksc155d.20{s}") for s in "ngl"]
    assert convert_main(["rinex", str(obs), *navs, "--truth-static", "22.299915404,114.177707462,4.89",
                         "-o", str(out)]) == 0
    log = read_log(out, topics=("obs", "truth"))
    np.testing.assert_array_equal(log.truth.t_gps_s, np.unique(log.obs.epoch_t_gps_s))
    assert len(log.truth) == 40
    # The same point as the file reference, read with the observations' week.
    csv = read_truth(hk_dir / "groundTruth_TST.csv", gps_week=2108)
    assert np.abs(log.truth.p_ecef_m - csv.p_ecef_m[0]).max() < TOL_M
    # Both at once is a usage error (one line, exit 1), as is a point off the Earth.
    assert convert_main(["rinex", str(obs), *navs, "--truth-static", "22.3,114.2,4.9",
                         "--truth", str(hk_dir / "groundTruth_TST.csv"), "-o", str(tmp_path / "b.mcap")]) == 1
    assert convert_main(["rinex", str(obs), *navs, "--truth-static", "22.3,114.2,nan",
                         "-o", str(tmp_path / "c.mcap")]) == 1


def test_real_hk_file_cut_anywhere_in_its_last_line_is_refused(hk_dir: Path, tmp_path: Path) -> None:
    data = (hk_dir / "groundTruth_TST.csv").read_bytes()
    start = data.rstrip(b"\n").rindex(b"\n") + 1  # first byte of the last row
    p = tmp_path / "cut.csv"
    # Every cut strictly inside the last row leaves a partial number or missing fields.
    for end in range(start + 1, len(data) - 1):
        p.write_bytes(data[:end])
        with pytest.raises(InputError, match="cut off"):
            read_truth(p, gps_week=2108)
    # Cut at a line boundary, or only the final newline lost: complete rows, accepted.
    p.write_bytes(data[:start])
    assert len(read_truth(p, gps_week=2108)) == 156
    p.write_bytes(data[:-1])
    assert len(read_truth(p, gps_week=2108)) == 157


@pytest.mark.parametrize("case, edit, match", [
    ("nan cell", lambda rows: rows[:2] + [rows[2].replace("4.890000000", "nan")] + rows[3:], "height is nan"),
    ("text cell", lambda rows: rows[:2] + [rows[2].replace("22.299915404", "x")] + rows[3:], "not a number"),
    ("backwards", lambda rows: [rows[1], rows[0]] + rows[2:], "backwards"),
])
def test_bad_headerless_rows_are_named_not_called_ambiguous(tmp_path: Path, case: str, edit, match: str) -> None:
    rows = [f"{t:.0f},{t:.0f},22.299915404,114.177707462,4.890000000\n" for t in range(270149, 270159)]
    p = write(tmp_path, "gt.csv", "".join(edit(rows)))
    with pytest.raises(InputError, match=match):
        read_truth(p, gps_week=WEEK)


@pytest.mark.parametrize("frac", [0.1, 0.5, 0.99])
def test_real_rtklib_pos_cut_is_refused(walk_dir: Path, tmp_path: Path, frac: float) -> None:
    data = (walk_dir / "gnss_1730_sf.pos").read_bytes()
    end = int(len(data) * frac)
    if data[end - 1:end] == b"\n":  # a cut on a line boundary leaves complete rows: move it into a row
        end += 10
    p = tmp_path / "cut.pos"
    p.write_bytes(data[:end])
    with pytest.raises(InputError, match="cut off"):
        read_truth(p)
