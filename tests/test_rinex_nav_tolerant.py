"""Tolerant RINEX navigation reading: blank fields, damaged records, RINEX 2/3/4 layouts, and the
Hong Kong SatRef files that the georinex-based reader refused.

The small files are written by the tests from broadcast values of the HKSC station files
(2020-06-03, GPS week 2108), in the column layout of the RINEX 2.11, 3.02 and 4.00 specifications.
"""

from __future__ import annotations

import collections
import logging
from pathlib import Path

import numpy as np
import pytest

from plumbing.errors import InputError
from gnss_io.orbits import EphemerisTable, satellite_states
from gnss_io.readers.rinex_nav import read_rinex_nav
from gnss_io.types import GlonassEphemeris, KeplerEphemeris, gps_seconds

LOGGER = "gnss_io.readers.rinex_nav"

# Broadcast values (record order of the RINEX 3 tables); None = a blank field.
G01 = ("G01", "2020 06 03 04 00 00", [
    -3.875135444105e-04, -2.046363078989e-12, 0.0,
    30.0, -28.8125, 3.931592384987e-09, -1.369243309223e-01,
    -1.380220055580e-06, 9.921872173436e-03, 1.188740134239e-05, 5.153626827240e+03,
    2.736000000000e+05, 7.264316082001e-08, 2.949004001557e+00, 9.685754776001e-08,
    9.806299748546e-01, 1.658437500000e+02, 7.839401007433e-01, -7.797110512797e-09,
    4.428755973063e-10, 1.0, 2108.0, 0.0,
    2.0, 0.0, 5.122274160385e-09, 30.0,
    2.664000000000e+05, None])
E08_FNAV = ("E08", "2020 06 03 02 20 00", [
    6.169276195578e-03, -5.456968210638e-12, 0.0,
    62.0, -76.90625, 3.774085932662e-09, -1.362320870110e+00,
    -3.440305590630e-06, 3.839121200144e-04, 5.643814802170e-06, 5.440611591339e+03,
    2.676000000000e+05, 5.401670932770e-08, -1.518578609957e+00, -3.352761268616e-08,
    9.591276231039e-01, 2.190000000000e+02, -7.132393531677e-01, -5.925603968047e-09,
    -5.018065962759e-10, 258.0, 2108.0, 0.0,
    3.12, 0.0, -6.053596735001e-09, 0.0,
    2.683000000000e+05])
E07_INAV = ("E07", "2020 06 03 01 50 00", [
    -3.904479672201e-04, -5.201172825764e-12, 0.0,
    59.0, -63.40625, 3.712297580449e-09, -2.094451773889e+00,
    -3.067776560783e-06, 4.381372127682e-04, 6.066635251045e-06, 5.440615736008e+03,
    2.658000000000e+05, -1.117587089539e-07, -1.512161935271e+00, -5.401670932770e-08,
    9.531951289517e-01, 2.038437500000e+02, -9.882484060214e-01, -5.894531245172e-09,
    -5.689522741825e-10, 517.0, 2108.0, 0.0,
    3.12, 0.0, 3.026798367500e-09, 3.492459654808e-09,
    2.665540000000e+05])
# BeiDou records as Leica Spider writes them: the spare fields and the end of line 8 blank.
C01_D2 = ("C01", "2020 06 03 02 00 00", [
    -4.543960094452e-04, 3.551292593329e-11, 0.0,
    0.0, 8.076250000000e+02, 4.378396756266e-09, -2.524352776031e+00,
    2.648681402206e-05, 5.575796822086e-04, -5.341134965420e-06, 6.493320602417e+03,
    2.664000000000e+05, 3.539025783539e-08, -2.633888487799e+00, -1.005828380585e-07,
    6.996002094997e-02, 1.557343750000e+02, 1.972493893671e+00, -3.315495211709e-09,
    4.403754860771e-10, None, 752.0, None,
    2.0, 0.0, -5.199999986161e-09, -1.019999995577e-08,
    2.664004000000e+05, 0.0])
C11_D1 = ("C11", "2020 06 03 01 00 00", [
    -4.041306674480e-04, -2.374722640752e-11, 0.0,
    1.0, -1.351562500000e+02, 3.134773329805e-09, -2.866344047901e+00,
    -6.882939487696e-06, 1.829850603826e-03, 9.506940841675e-06, 5.282606054306e+03,
    2.628000000000e+05, -9.313225746155e-10, 2.255467754268e+00, 5.122274160385e-09,
    9.900856307092e-01, 1.840937500000e+02, -2.107264971564e+00, -6.488484416423e-09,
    -1.110760580736e-10, None, 752.0, None,
    2.0, 0.0, 3.999999886872e-09, 1.099999979992e-09,
    2.628000000000e+05, 0.0])
# GLONASS (UTC epoch): −τn, +γn, tk; X, Ẋ, Ẍ, health; Y, Ẏ, Ÿ, slot; Z, Ż, Z̈, age (km ...).
R01 = ("R01", "2020 06 03 01 45 00", [
    6.247963756323e-05, 0.0, 2.646300000000e+05,
    8.498656250000e+03, -1.179232597351e+00, -1.862645149231e-09, 0.0,
    1.964758984375e+04, -1.494419097900e+00, 0.0, 1.0,
    -1.387758398438e+04, -2.834570884705e+00, 1.862645149231e-09, 0.0])
# QZSS (J01's orbit: sqrt(A) 6493 m^0.5, e 0.075) with G01's clock/harmonics; fit flag 0 = 2 h.
J01 = ("J01", G01[1], G01[2][:8] + [7.5e-02, G01[2][9], 6.493e+03] + G01[2][11:28] + [0.0])
# SBAS (4 lines) and IRNSS (8 lines): no model downstream, skipped with a count.
S20 = ("S20", "2020 06 03 04 00 00", [0.0, 0.0, 2.6e5] + [1.0e4, 0.0, 0.0, 0.0] * 3)
I02 = ("I02", G01[1], [x if x is not None else 0.0 for x in G01[2]])
KLOBUCHAR = ([6.5193e-09, 2.2352e-08, -5.9605e-08, -1.1921e-07], [8.6016e+04, 9.8304e+04, -6.5536e+04, -5.2429e+05])

HK_NAV = [f"hksc155{h}.20{s}" for h in "cd" for s in "nglb"]


# --------------------------------------------------------------------------- writers

def _d19(x: float | None) -> str:
    """RINEX 3 number: D19.12 with one digit before the point; None -> a blank field."""
    return " " * 19 if x is None else f"{x: .12E}".replace("E", "D")


def _d19_v2(x: float) -> str:
    """RINEX 2 number: 0.dddddddddddd (12 digits), as CCRINEXN writes it."""
    if x == 0.0:
        return " 0.000000000000D+00"
    mant, exp = f"{abs(x):.11E}".split("E")
    return f"{'-' if x < 0 else ' '}0.{mant.replace('.', '')}D{int(exp) + 1:+03d}"


def _record_v3(rec, *, cut_trailing_blanks: bool = False) -> list[str]:
    sat, epoch, v = rec
    lines = [f"{sat} {epoch}" + "".join(_d19(x) for x in v[:3])]
    for i in range(3, len(v), 4):
        lines.append("    " + "".join(_d19(x) for x in v[i:i + 4]))
    return [ln.rstrip() for ln in lines] if cut_trailing_blanks else [ln.ljust(80) for ln in lines]


def _header(version: str, system: str, extra: list[str] = ()) -> list[str]:
    kind = {"M": "M: MIXED", "C": "C: BEIDOU", "G": "G: GPS"}[system]
    lines = [f"{version:>9}           N: GNSS NAV DATA    {kind:<20}RINEX VERSION / TYPE",
             "test writer         fgo                 20200603 040431 UTC PGM / RUN BY / DATE"]
    lines += list(extra)
    lines += ["    18    18  1929     7".ljust(60) + "LEAP SECONDS",
              " " * 60 + "END OF HEADER"]
    return lines


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def _ionosphere_v3() -> list[str]:
    a, b = KLOBUCHAR
    return [("GPSA " + "".join(f"{x:12.4E}".replace("E", "D") for x in a)).ljust(60) + "IONOSPHERIC CORR",
            ("GPSB " + "".join(f"{x:12.4E}".replace("E", "D") for x in b)).ljust(60) + "IONOSPHERIC CORR"]


# --------------------------------------------------------------------------- blank fields

def test_beidou_record_with_blank_spare_and_trailing_fields_reads_like_the_filled_one(tmp_path):
    blank = _write(tmp_path / "blank.20b", _header("3.02", "C") + _record_v3(C01_D2) + _record_v3(C11_D1))
    # The same broadcasts with every spare written as 0 and the lines padded to 80 columns.
    filled_values = [tuple((r[0], r[1], [0.0 if x is None else x for x in r[2]])) for r in (C01_D2, C11_D1)]
    filled = _write(tmp_path / "filled.20b", _header("3.02", "C") + sum((_record_v3(r) for r in filled_values), []))
    got, _ = read_rinex_nav([blank])
    want, _ = read_rinex_nav([filled])
    assert got == want and len(got) == 2
    c01 = got[0]
    # BDT 2020-06-03 02:00:00 = Wednesday 02:00 of BDT week 752 = GPS week 2108, GPS = BDT + 14 s
    assert c01.sat_id == "C01"
    assert c01.toc_gps_s == gps_seconds(2108, 3 * 86400 + 7200 + 14.0)
    assert c01.toe_gps_s == gps_seconds(2108, 266400.0 + 14.0)
    assert c01.tgd_s == -5.199999986161e-09  # TGD1 (B1I), not TGD2
    assert c01.sqrt_a_sqrtm == 6.493320602417e+03 and c01.iode == 0


def test_lines_cut_after_their_last_number_and_a_missing_last_line_are_read(tmp_path):
    # Writers strip trailing blanks; Galileo records often end after the transmission time, and
    # a record without its last line (transmission time, fit interval) still has every orbit value.
    lines = _header("3.02", "M") + _record_v3(C01_D2, cut_trailing_blanks=True) + _record_v3(E08_FNAV)[:-1]
    got, _ = read_rinex_nav([_write(tmp_path / "cut.rnx", lines)])
    want, _ = read_rinex_nav([_write(tmp_path / "full.rnx", _header("3.02", "M") + _record_v3(C01_D2) + _record_v3(E08_FNAV))])
    assert got == want and len(got) == 2


def test_numbers_that_touch_each_other_are_split_by_columns(tmp_path):
    (g01,), _ = read_rinex_nav([_write(tmp_path / "g.rnx", _header("3.02", "G") + _record_v3(G01))])
    line = _record_v3(G01)[1]
    assert "D+01-2.881250000000D+01" in line  # IODE and Crs touch: no space between the numbers
    assert (g01.iode, g01.crs_m) == (30, -28.8125)


# --------------------------------------------------------------------------- damaged records

def test_damaged_records_among_good_ones_are_skipped_with_one_warning(tmp_path, caplog):
    bad_number = _record_v3(E08_FNAV)
    bad_number[2] = bad_number[2][:4] + "  3.4403OS5590630D-06" + bad_number[2][25:]  # an O for a 0
    no_sqrt_a = _record_v3((C11_D1[0], C11_D1[1], C11_D1[2][:10] + [None] + C11_D1[2][11:]))
    zero_orbit = _record_v3((G01[0], "2020 06 03 06 00 00", [0.0] * 29))  # zero-filled by a broken writer
    lines = (_header("3.02", "M") + _record_v3(G01) + bad_number + _record_v3(C01_D2) + no_sqrt_a
             + zero_orbit + _record_v3(E07_INAV))
    path = _write(tmp_path / "damaged.rnx", lines)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        records, _ = read_rinex_nav([path])
    assert [r.sat_id for r in records] == ["C01", "E07", "G01"]
    assert caplog.messages == [f"{path}: 3 of 6 records skipped (damaged), 3 kept"]


def test_a_record_whose_epoch_line_is_damaged_is_counted_and_its_neighbour_kept(tmp_path, caplog):
    broken = _record_v3(C11_D1)
    broken[0] = "C1l" + broken[0][3:]  # not a record start: its lines follow G01's
    path = _write(tmp_path / "glued.rnx", _header("3.02", "M") + _record_v3(G01) + broken + _record_v3(C01_D2))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        records, _ = read_rinex_nav([path])
    assert [r.sat_id for r in records] == ["C01", "G01"]
    assert caplog.messages == [f"{path}: 1 of 3 records skipped (damaged), 2 kept"]


@pytest.mark.parametrize("cut", [8, 20, 30])  # inside the 1st (cols 4-22) or 2nd number
def test_a_file_cut_inside_the_last_number_of_its_last_record_is_refused_or_kept_on_request(tmp_path, caplog, cut):
    # Only the transmission time / fit interval line is cut: the orbit is whole, yet the file
    # is truncated, and the cut number (0.26 of 0.266400000000D+06) is not the broadcast one.
    text = "\n".join(_header("3.02", "M") + _record_v3(G01) + _record_v3(C01_D2))
    last = text.rfind("\n") + 1
    path = tmp_path / "cut.rnx"
    path.write_text(text[:last + cut])
    with pytest.raises(InputError, match="ends inside a record"):
        read_rinex_nav([path])  # refused by default, like every other input cut short
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        records, _ = read_rinex_nav([path], accept_truncated=True)
    assert [r.sat_id for r in records] == ["G01"]
    assert caplog.messages == [f"{path}: 1 of 2 records skipped (damaged; the file ends inside a record: cut short?), 1 kept"]


def test_a_file_without_a_final_line_end_is_read_whole(tmp_path, caplog):
    text = "\n".join(_header("3.02", "M") + _record_v3(G01) + _record_v3(C01_D2, cut_trailing_blanks=True))
    path = tmp_path / "no_newline.rnx"
    path.write_text(text)
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        records, _ = read_rinex_nav([path])
    assert [r.sat_id for r in records] == ["C01", "G01"] and not caplog.messages


def test_a_file_whose_every_record_is_damaged_is_refused(tmp_path):
    recs = [_record_v3(r) for r in (G01, C01_D2)]
    for rec in recs:
        rec[3] = rec[3][:4] + "?" * 19 + rec[3][23:]  # toe unreadable
    path = _write(tmp_path / "all_bad.rnx", _header("3.02", "M") + sum(recs, []))
    with pytest.raises(InputError, match=r"all_bad\.rnx: no usable navigation record, 2 of 2 damaged"):
        read_rinex_nav([path])


# --------------------------------------------------------------------------- RINEX 4

def _glonass_v4_line() -> str:
    # RINEX 4 GLONASS line 5: status flags, L1/L2 group delay difference, URAI, health flags.
    return "    " + _d19(179.0) + _d19(-1.862645149231e-09) + _d19(0.0) + _d19(0.0)


def _rinex4_mixed() -> list[str]:
    lines = _header("4.00", "M")
    lines += ["> STO G01 LNAV", "    2020 06 03 00 00 00 GPUT" + " " * 56,
              "    " + _d19(2.664e5) + _d19(-2.793967723846e-09) + _d19(-7.993605777e-15) + _d19(0.0)]
    a, b = KLOBUCHAR
    lines += ["> ION G01 LNAV", "    2020 06 03 00 00 00" + "".join(_d19(x) for x in a[:3]),
              "    " + "".join(_d19(x) for x in [a[3], *b[:3]]), "    " + _d19(b[3])]
    lines += ["> ION E08 IFNV", "    2020 06 03 00 00 00" + "".join(_d19(x) for x in (48.25, -0.011719, 0.0075684)),
              "    " + _d19(0.0)]
    lines += ["> EOP G01 LNAV", "    2020 06 03 00 00 00" + "".join(_d19(x) for x in (0.1, 1e-3, 0.0)),
              " " * 23 + "".join(_d19(x) for x in (0.3, 1e-3, 0.0)), "    " + "".join(_d19(x) for x in (2.6e5, -0.2, 1e-4, 0.0))]
    for rec, message in ((G01, "LNAV"), (E08_FNAV, "FNAV"), (E07_INAV, "INAV"), (C01_D2, "D2"), (C11_D1, "D1"),
                         (J01, "LNAV"), (S20, "SBAS"), (I02, "LNAV")):
        lines += [f"> EPH {rec[0]} {message}"] + _record_v3(rec)
    lines += ["> EPH R01 FDMA"] + _record_v3(R01) + [_glonass_v4_line()]
    # A CNAV record (9 lines, another layout): no model for it here, skipped.
    lines += ["> EPH G05 CNAV", _record_v3(G01)[0].replace("G01", "G05")] + ["    " + _d19(1.0) * 4] * 8
    return lines


def test_rinex4_records_equal_the_same_broadcasts_written_as_rinex3(tmp_path, caplog):
    v3 = _header("3.04", "M", _ionosphere_v3()) + sum(
        (_record_v3(r) for r in (G01, E08_FNAV, E07_INAV, C01_D2, C11_D1, J01, S20, I02, R01)), [])
    with caplog.at_level(logging.DEBUG, logger=LOGGER):
        got, iono4 = read_rinex_nav([_write(tmp_path / "mixed4.rnx", _rinex4_mixed())])
        want, iono3 = read_rinex_nav([_write(tmp_path / "mixed3.rnx", v3)])
    assert got == want
    assert [r.sat_id for r in got] == ["C01", "C11", "E07", "E08", "G01", "J01", "R01"]
    assert iono4 == iono3 and iono4 is not None
    assert iono4.alpha == tuple(KLOBUCHAR[0]) and iono4.beta == tuple(KLOBUCHAR[1])
    assert not [m for m in caplog.messages if "damaged" in m]
    # the skips are counted, not silent
    assert any("1 G CNAV" in m and "1 I" in m and "1 S" in m for m in caplog.messages if "mixed4" in m)
    assert any("1 I, 1 S" in m for m in caplog.messages if "mixed3" in m)
    by_sat = {r.sat_id: r for r in got}
    # Data source 258 (bits 1, 8): F/NAV, clock for E1/E5a -> BGD(E1,E5a); 517 (bits 0, 2, 9):
    # I/NAV, clock for E1/E5b -> BGD(E1,E5b).
    assert by_sat["E08"].tgd_s == -6.053596735001e-09
    assert by_sat["E07"].tgd_s == 3.492459654808e-09
    assert by_sat["J01"].fit_interval_s == 2 * 3600.0 and by_sat["G01"].fit_interval_s == 4 * 3600.0
    r01 = by_sat["R01"]
    assert isinstance(r01, GlonassEphemeris) and r01.freq_slot == 1
    # km -> m; 1e-6 m: the product km × 1000 rounds in the last bit
    assert r01.p_ecef_m == pytest.approx((8.498656250000e+06, 1.964758984375e+07, -1.387758398438e+07), abs=1e-6)
    assert r01.toe_gps_s == gps_seconds(2108, 3 * 86400 + 6300 + 18.0)  # UTC + 18 s


def test_glonass_fifth_line_of_rinex_305_is_read_past(tmp_path):
    v302, _ = read_rinex_nav([_write(tmp_path / "r302.rnx", _header("3.02", "M") + _record_v3(R01) + _record_v3(G01))])
    v305, _ = read_rinex_nav([_write(tmp_path / "r305.rnx", _header("3.05", "M") + _record_v3(R01)
                                     + [_glonass_v4_line()] + _record_v3(G01))])
    assert v305 == v302 and len(v302) == 2


def test_rinex4_file_with_only_skipped_messages_is_refused(tmp_path):
    lines = _header("4.00", "M") + ["> EPH G05 CNAV", _record_v3(G01)[0]] + ["    " + _d19(1.0) * 4] * 8
    with pytest.raises(InputError, match="no GPS/GLONASS/Galileo/BeiDou/QZSS ephemeris records"):
        read_rinex_nav([_write(tmp_path / "cnav_only.rnx", lines)])


# --------------------------------------------------------------------------- RINEX 2

def test_rinex2_gps_with_ion_alpha_beta_equals_the_rinex3_record(tmp_path):
    sat, epoch, v = G01
    v = [float(f"{x:.11E}") if x is not None else 0.0 for x in v]  # 12 digits: exact in both layouts
    a, b = KLOBUCHAR
    header = ["     2.11           N: GPS NAV DATA".ljust(60) + "RINEX VERSION / TYPE",
              ("  " + "".join(f"{x:12.4E}".replace("E", "D") for x in a)).ljust(60) + "ION ALPHA",
              ("  " + "".join(f"{x:12.4E}".replace("E", "D") for x in b)).ljust(60) + "ION BETA",
              "    18".ljust(60) + "LEAP SECONDS", " " * 60 + "END OF HEADER"]
    body = [" 1 20  6  3  4  0  0.0" + "".join(_d19_v2(x) for x in v[:3])]
    body += ["   " + "".join(_d19_v2(x) for x in v[i:i + 4]) for i in range(3, len(v), 4)]
    (r2,), iono = read_rinex_nav([_write(tmp_path / "hksc155e.20n", header + body)])
    (r3,), _ = read_rinex_nav([_write(tmp_path / "g.rnx", _header("3.02", "G") + _record_v3((sat, epoch, v)))])
    assert r2 == r3
    assert iono is not None and iono.alpha == tuple(a) and iono.beta == tuple(b)
    assert r2.toc_gps_s == gps_seconds(2108, 3 * 86400 + 4 * 3600.0)


def test_compressed_file_reads_like_the_plain_one(tmp_path):
    import gzip

    lines = _header("3.02", "M", _ionosphere_v3()) + _record_v3(G01) + _record_v3(C01_D2)
    plain = _write(tmp_path / "nav.rnx", lines)
    packed = tmp_path / "nav.rnx.gz"
    packed.write_bytes(gzip.compress(plain.read_bytes()))
    assert read_rinex_nav([packed]) == read_rinex_nav([plain])


# --------------------------------------------------------------------------- the Hong Kong files

@pytest.fixture(scope="module")
def hk_dir(shared_data) -> Path:
    path = shared_data / "hk_tst_static_2020"
    if not path.is_dir():
        pytest.skip(f"{path} not found")
    return path


def test_every_hong_kong_navigation_file_is_read_whole(hk_dir, caplog):
    for name in HK_NAV:
        with caplog.at_level(logging.WARNING, logger=LOGGER):
            records, _ = read_rinex_nav([hk_dir / name])
        text = (hk_dir / name).read_text().splitlines()
        end = next(i for i, ln in enumerate(text) if "END OF HEADER" in ln)
        n_text = sum(ln[:1].isalpha() for ln in text[end + 1:])
        # Every record of the text is there (the Galileo files repeat some broadcasts verbatim).
        n_unique = len({tuple(text[i:i + 3]) for i in range(end + 1, len(text)) if text[i][:1].isalpha()})
        assert n_unique <= len(records) <= n_text, name
    assert not caplog.messages


def test_hong_kong_orbits_are_sane_at_the_observation_epochs(hk_dir):
    records, iono = read_rinex_nav([hk_dir / n for n in HK_NAV])
    assert iono is not None  # GPSA/GPSB of the .20n headers
    table = EphemerisTable.from_records(records)
    t0 = gps_seconds(2108, 3 * 86400 + 3 * 3600 + 2 * 60 + 27.0)  # TIME OF FIRST OBS (GPST)
    t_s = t0 + np.arange(0.0, 986.0, 60.0)
    sats = sorted({r.sat_id for r in records})
    sat_q = np.repeat(sats, t_s.size)
    states = satellite_states(table, sat_q, np.tile(t_s, len(sats)))
    radius_km = np.linalg.norm(states.p_ecef_m, axis=1) / 1e3
    ok = states.valid
    n_valid = collections.Counter(s[0] for s in sat_q[ok])
    # Satellites with a healthy record for the hour, per system.
    assert n_valid["G"] >= 8 * t_s.size and n_valid["E"] >= 8 * t_s.size
    assert n_valid["C"] >= 10 * t_s.size and n_valid["R"] >= 6 * t_s.size
    # MEO 25,500 (GLONASS) to 29,600 km (Galileo); BeiDou GEO/IGSO a = 42,164 km, and with
    # their e <= 0.01 the radius stays within a·e = 420 km of it.
    geo_igso = np.isin(sat_q, [f"C{p:02d}" for p in (*range(1, 11), 13, 16, 38, 39, 40, 59, 60, 61, 62)])
    meo = ok & ~geo_igso
    assert np.all((radius_km[meo] > 25_000) & (radius_km[meo] < 30_000))
    assert np.all(np.abs(radius_km[ok & geo_igso] - 42_164) < 450)


def test_hong_kong_gps_records_repeated_in_hours_c_and_d_are_identical(hk_dir):
    c, _ = read_rinex_nav([hk_dir / "hksc155c.20n"])
    d, _ = read_rinex_nav([hk_dir / "hksc155d.20n"])
    by_key_c = {(r.sat_id, r.toe_gps_s, r.iode): r for r in c}
    shared = [(r, by_key_c[(r.sat_id, r.toe_gps_s, r.iode)]) for r in d if (r.sat_id, r.toe_gps_s, r.iode) in by_key_c]
    assert len(shared) >= 5
    for rd, rc in shared:
        assert rd == rc, rd.sat_id
    both, _ = read_rinex_nav([hk_dir / "hksc155c.20n", hk_dir / "hksc155d.20n"])
    assert len(both) == len(c) + len(d) - len(shared)


def test_hong_kong_records_equal_what_rtklib_reads_from_the_same_files(hk_dir):
    # RTKLIB (readrnx, via pyrtklib) is the independent reader that accepted these files.
    p = pytest.importorskip("pyrtklib")
    obs, nav, sta = p.obs_t(), p.nav_t(), p.sta_t()
    for name in HK_NAV:
        assert p.readrnx(str(hk_dir / name), 1, "", obs, nav, sta) > 0
    ours, _ = read_rinex_nav([hk_dir / n for n in HK_NAV])
    systems = {p.SYS_GPS: "G", p.SYS_GAL: "E", p.SYS_CMP: "C", p.SYS_GLO: "R"}

    def sat_id(sat: int) -> str:
        prn = p.Arr1Dint(1)
        return f"{systems[p.satsys(sat, prn)]}{prn[0]:02d}"

    def gps_s(t) -> float:  # RTKLIB gtime_t (Unix seconds, GPST for ephemerides)
        return float(t.time) - 315964800.0 + float(t.sec)

    def kepler_key(sat, toe, toc, af0, sqrt_a, e, i0, m0, omega, omega_dot, tgd, iode, health):
        return (sat, toe, toc, af0, sqrt_a, e, i0, m0, omega, omega_dot, tgd, iode, health)

    theirs = set()
    for i in range(nav.n):
        e = nav.eph[i]
        sat = sat_id(e.sat)
        # Galileo: RTKLIB keeps both BGDs; the one of the message's clock (data source bit 8 = F/NAV).
        tgd = e.tgd[1] if sat[0] == "E" and not e.code & (1 << 8) else e.tgd[0]
        # RTKLIB stores A; its square root differs from the file's sqrt(A) in the last bit.
        theirs.add(kepler_key(sat, gps_s(e.toe), gps_s(e.toc), e.f0, round(e.A ** 0.5, 6), e.e, e.i0, e.M0,
                              e.omg, e.OMGd, tgd, e.iode, e.svh))
    mine = {kepler_key(r.sat_id, r.toe_gps_s, r.toc_gps_s, r.af0_s, round(r.sqrt_a_sqrtm, 6), r.e, r.i0_rad,
                       r.m0_rad, r.omega_rad, r.omega_dot_radps, r.tgd_s, r.iode, r.health)
            for r in ours if isinstance(r, KeplerEphemeris)}
    assert mine == theirs
    glonass_theirs = {(sat_id(g.sat), gps_s(g.toe), -g.taun, g.frq, g.svh, tuple(round(x, 6) for x in g.pos))
                      for g in (nav.geph[i] for i in range(nav.ng))}
    glonass_mine = {(r.sat_id, r.toe_gps_s, r.clk_bias_s, r.freq_slot, r.health, tuple(round(x, 6) for x in r.p_ecef_m))
                    for r in ours if isinstance(r, GlonassEphemeris)}
    assert glonass_mine == glonass_theirs


@pytest.mark.parametrize("edit", ["delete", "repeat"])
def test_a_lost_or_repeated_line_never_shifts_values_into_wrong_fields(tmp_path, edit):
    # Whatever line is lost or repeated, each record read is one of the originals or skipped.
    records = [_record_v3(r) for r in (G01, C01_D2, E07_INAV)] + [_record_v3(R01)]
    header = _header("3.02", "M")
    original, _ = read_rinex_nav([_write(tmp_path / "orig.rnx", header + sum(records, []))])
    body = sum(records, [])
    for i in range(len(body)):
        lines = body[:i] + body[i + 1:] if edit == "delete" else body[:i + 1] + body[i:]
        # (a line lost from the last record looks like a cut file: accepted here on request)
        got, _ = read_rinex_nav([_write(tmp_path / f"{edit}{i}.rnx", header + lines)], accept_truncated=True)
        assert set(got) <= set(original), (edit, i)
        assert len(got) >= len(original) - 2, (edit, i)  # at most the edited record and one neighbour
