"""The RTKLIB peer wrapper (benchmarks/rtklib_peer.py) on the real Berlin and walk files."""

from __future__ import annotations

import re
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyrtklib")

from benchmarks.rtklib_peer import (  # noqa: E402
    ChiSquare,
    RtklibConfig,
    convert_ubx_to_rinex,
    log_to_rinex,
    read_rinex,
    run_postpos,
    solve_single_point,
)
from gnss_io.metrics import error_stats_m, horizontal_errors_m  # noqa: E402
from gnss_io.types import gps_week_tow  # noqa: E402

BERLIN_FIRST_TOW_S = 126641.7  # data README: first epoch 11:10:41.7 GPST, week 1900
BERLIN_WEEK = 1900


def _berlin_files(berlin_dir: Path) -> tuple[Path, list[Path]]:
    return berlin_dir / "Berlin_Potsdamer_Platz.obs", [berlin_dir / "brdc1580.16n", berlin_dir / "brdc1580.16g"]


@pytest.fixture(scope="module")
def berlin_rtklib(berlin_dir):
    obs, navs = _berlin_files(berlin_dir)
    return read_rinex(obs, navs)


@pytest.fixture(scope="module")
def berlin_truth(berlin_dir):
    from gnss_io.readers.truth import read_truth

    return read_truth(berlin_dir / "ground_truth_librsf.txt", time_offset_s=BERLIN_FIRST_TOW_S, gps_week=BERLIN_WEEK)


@pytest.fixture(scope="module")
def berlin_first_60s(berlin_rtklib):
    t0 = berlin_rtklib.epoch_t_gps_s[0]
    return solve_single_point(berlin_rtklib, RtklibConfig(chi_square=ChiSquare.REPORT), t_end_gps_s=t0 + 60.0)


def _rinex2_epoch_tags_gps_s(path: Path) -> np.ndarray:
    """Epoch-line times of a RINEX 2 observation file (GPS time scale), read as plain text."""
    line_re = re.compile(r"^ (\d{2}) ([ \d]\d) ([ \d]\d) ([ \d]\d) ([ \d]\d) ([ \d]\d\.\d{7})  [01] ")
    gps_epoch = datetime(1980, 1, 6)
    out = []
    for line in path.read_text().splitlines():
        m = line_re.match(line)
        if m:
            y, mo, d, h, mi = (int(v) for v in m.groups()[:5])
            out.append((datetime(2000 + y, mo, d, h, mi) - gps_epoch).total_seconds() + float(m.group(6)))
    return np.array(out)


def test_epoch_tags_are_the_rinex_epoch_lines_in_gps_seconds(berlin_dir, berlin_rtklib):
    week, tow = gps_week_tow(berlin_rtklib.epoch_t_gps_s)
    assert int(week[0]) == BERLIN_WEEK
    assert tow[0] == pytest.approx(BERLIN_FIRST_TOW_S, abs=1e-6)
    # The file's own epoch lines (7 decimals, e.g. 42.3999998) are the oracle, to 1 µs.
    tags = _rinex2_epoch_tags_gps_s(berlin_dir / "Berlin_Potsdamer_Platz.obs")
    np.testing.assert_allclose(berlin_rtklib.epoch_t_gps_s, tags, rtol=0, atol=1e-6)


def test_first_60s_horizontal_rmse_is_urban_single_point_size(berlin_first_60s, berlin_truth):
    # Every epoch of the first 60 s finds its reference by GPS time (a time-scale slip of
    # even 1 s leaves epochs unmatched at the ends; a wrong epoch base matches none).
    err = horizontal_errors_m(berlin_first_60s.t_gps_s, berlin_first_60s.p_ecef_m, berlin_truth)
    stats = error_stats_m(err)
    assert berlin_first_60s.n_epochs == 285  # as smartLoc's first-60 s table
    assert stats.n_matched == 285
    # Klobuchar-corrected L1 SPP is 2-5 m in open sky; here smartLoc labels 59 % of the
    # first-minute observations NLOS, which puts RTKLIB in the tens of metres (FACTS.md:
    # 35.8 m over the drive). Outside 15-70 m the wrapper's settings or geometry are wrong.
    assert 15.0 < stats.h_rmse_m < 70.0


def test_reject_rule_drops_exactly_the_chi_square_failures(berlin_rtklib, berlin_first_60s):
    t0 = berlin_rtklib.epoch_t_gps_s[0]
    strict = solve_single_point(berlin_rtklib, RtklibConfig(chi_square=ChiSquare.REJECT), t_end_gps_s=t0 + 60.0)
    report = berlin_first_60s
    np.testing.assert_array_equal(strict.valid, report.valid & ~report.chi_square_failed)
    np.testing.assert_allclose(strict.p_ecef_m[strict.valid], report.p_ecef_m[strict.valid], atol=1e-6)


def test_pntpos_loop_reproduces_rtklib_postpos(berlin_dir, berlin_rtklib, tmp_path):
    obs, navs = _berlin_files(berlin_dir)
    loop = solve_single_point(berlin_rtklib, RtklibConfig(chi_square=ChiSquare.REJECT))
    run = run_postpos(obs, navs, tmp_path / "berlin.pos")
    # postpos prints RTKLIB's solution time (tag minus receiver clock, |clock| < 1 ms for a
    # u-blox receiver) to 1 ms, and positions to 0.1 mm.
    k = np.searchsorted(loop.t_gps_s, run.t_gps_s - 0.002)
    assert run.t_gps_s.shape[0] == int(loop.valid.sum())
    assert np.all(np.abs(loop.t_gps_s[k] - run.t_gps_s) < 0.002)
    np.testing.assert_allclose(loop.p_ecef_m[k], run.p_ecef_m, atol=1e-3)


def test_log_as_rinex_gives_rtklib_the_same_solution(berlin_dir, berlin_rtklib, tmp_path):
    from gnss_io.convert import from_rinex

    obs, navs = _berlin_files(berlin_dir)
    log = from_rinex(obs, navs)
    obs_out, nav_out = log_to_rinex(log, tmp_path, "berlin")
    written = read_rinex(obs_out, [nav_out])
    a = solve_single_point(berlin_rtklib)
    b = solve_single_point(written)
    assert b.n_epochs == a.n_epochs
    # Our reader keeps the epoch-line tags (georinex alone truncates them to whole ms), so the
    # written file (GPS LNAV + GLONASS records rewritten in RINEX 3) must be equivalent for
    # RTKLIB: same tags, positions far below a millimetre apart.
    np.testing.assert_allclose(b.t_gps_s, a.t_gps_s, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.p_ecef_m, a.p_ecef_m, atol=1e-6)


def test_our_rinex_reader_keeps_the_epoch_line_tags(berlin_dir):
    from gnss_io.readers.rinex_obs import read_rinex_obs

    path = berlin_dir / "Berlin_Potsdamer_Platz.obs"
    ours = read_rinex_obs(path)
    np.testing.assert_allclose(ours.epoch_t_gps_s, _rinex2_epoch_tags_gps_s(path), rtol=0, atol=1e-6)


def test_rtklib_ubx_decoder_tags_match_our_reader(walk_dir, tmp_path):
    from gnss_io.readers.ubx import read_ubx

    obs, nav = convert_ubx_to_rinex(walk_dir / "gnss_1730.ubx", tmp_path)
    rtk = read_rinex(obs, [nav])
    ours = read_ubx(walk_dir / "gnss_1730.ubx").obs
    np.testing.assert_allclose(rtk.epoch_t_gps_s, ours.epoch_t_gps_s, rtol=0, atol=1e-6)
