"""Receiver-format readers on the real recordings in ../shared/data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pymap3d
import pytest

from plumbing.errors import InputError
from gnss_io.readers.imu import STANDARD_GRAVITY_MPS2, mounting_from_rpy, read_imu_csv
from gnss_io.readers.odometry import read_librsf_odometry
from gnss_io.readers.rinex_obs import read_rinex_obs
from gnss_io.readers.smartloc import read_smartloc
from gnss_io.readers.truth import read_truth
from gnss_io.types import SECONDS_PER_WEEK, gps_week_tow

BERLIN_T0_TOW_S = 126641.7  # TIME OF FIRST OBS in the RINEX header, GPS week 1900


def test_rinex2_obs_epochs_and_signals(berlin_dir: Path) -> None:
    obs = read_rinex_obs(berlin_dir / "Berlin_Potsdamer_Platz.obs")
    # data/README: 1375 epochs, 8-19 satellites per epoch at 5 Hz
    assert obs.n_epochs == 1375
    counts = np.diff(obs.epoch_start)
    assert counts.min() >= 8 and counts.max() <= 21
    week, tow = gps_week_tow(obs.epoch_t_gps_s[0])
    assert week == 1900 and tow == pytest.approx(BERLIN_T0_TOW_S, abs=1e-6)
    assert np.median(np.diff(obs.epoch_t_gps_s)) == pytest.approx(0.2, abs=0.01)
    assert set(np.unique(obs.system)) == {"G", "R", "S"}
    assert set(np.unique(obs.signal)) == {"1C"}
    # pseudoranges of MEO satellites lie between ~19,000 and ~26,000 km (SBAS GEO up to ~40,000)
    meo = obs.system != "S"
    assert np.all((obs.pr_m[meo] > 1.9e7) & (obs.pr_m[meo] < 2.6e7))


def test_glonass_frequencies_need_slots(berlin_dir: Path) -> None:
    without = read_rinex_obs(berlin_dir / "Berlin_Potsdamer_Platz.obs")
    assert np.isnan(without.freq_hz[without.system == "R"]).all()
    with_slots = read_rinex_obs(berlin_dir / "Berlin_Potsdamer_Platz.obs", glonass_slots={"R01": 1})
    r01 = with_slots.freq_hz[with_slots.sat_id == "R01"]
    assert np.allclose(r01, 1602.5625e6)


def test_smartloc_table_matches_the_rinex_of_the_same_receiver(berlin_dir: Path) -> None:
    sl = read_smartloc(berlin_dir / "nlos_labels_rxm_rawx_first60s.csv")
    # data/README: 4355 rows, 285 epochs, 2574 NLOS, 1781 LOS
    assert sl.obs.n_epochs == 285 and sl.obs.n_obs == 4355
    assert int((sl.labels.nlos == 1).sum()) == 2574 and int((sl.labels.nlos == 0).sum()) == 1781
    assert sl.leap_seconds == 17
    rinex = read_rinex_obs(berlin_dir / "Berlin_Potsdamer_Platz.obs")
    # Both come from one u-blox receiver: same satellite at the same epoch -> same C/N0, Doppler
    # within the RINEX rounding, pseudorange within metres (the RINEX was made with a clock
    # steering/smoothing of its own, so not to the millimetre).
    k = np.flatnonzero(np.isclose(sl.obs.epoch_t_gps_s, rinex.epoch_t_gps_s[0], rtol=0.0, atol=0.01))
    assert k.size == 1, "the smartLoc table must contain the first RINEX epoch"
    e_sl = sl.obs.epoch(int(k[0]))
    e_rx = rinex.epoch(0)
    common, i_sl, i_rx = np.intersect1d(e_sl.sat_id, e_rx.sat_id, return_indices=True)
    assert common.size >= 15
    assert np.allclose(e_sl.cn0_dbhz[i_sl], e_rx.cn0_dbhz[i_rx])
    assert np.allclose(e_sl.doppler_hz[i_sl], e_rx.doppler_hz[i_rx], atol=2.0)
    d = e_sl.pr_m[i_sl] - e_rx.pr_m[i_rx]
    assert np.ptp(d) < 5.0  # a common clock offset only


def test_smartloc_reference_heading_is_east_counter_clockwise(berlin_dir: Path) -> None:
    sl = read_smartloc(berlin_dir / "nlos_labels_rxm_rawx_first60s.csv")
    # The reference velocity built from heading must agree with the motion of the reference
    # positions themselves (finite differences over 1 s at ~6 m/s).
    p = sl.truth.p_ecef_m
    lat, lon, _ = pymap3d.ecef2geodetic(*p[0])
    d = p[5] - p[0]
    e, n, _u = pymap3d.uvw2enu(*d, lat, lon)
    v = sl.truth.v_ecef_mps[2]
    ve, vn, _vu = pymap3d.uvw2enu(*v, lat, lon)
    assert np.degrees(np.arctan2(n, e)) == pytest.approx(np.degrees(np.arctan2(vn, ve)), abs=10.0)


def test_librsf_truth_and_odometry_share_the_drive_time(berlin_dir: Path) -> None:
    truth = read_truth(berlin_dir / "ground_truth_librsf.txt", time_offset_s=BERLIN_T0_TOW_S, gps_week=1900)
    odo = read_librsf_odometry(berlin_dir / "librsf_input_preprocessed.txt", time_offset_s=BERLIN_T0_TOW_S,
                               gps_week=1900)
    assert truth.t_gps_s[0] == pytest.approx(1900 * SECONDS_PER_WEEK + BERLIN_T0_TOW_S)
    assert len(odo) > 1000 and np.all(np.diff(odo.t_gps_s) >= 0)
    # Speeds of a car in town; the reference moves at the odometry speed (median over the drive).
    step = np.linalg.norm(np.diff(truth.p_ecef_m, axis=0), axis=1) / np.diff(truth.t_gps_s)
    assert np.median(step) == pytest.approx(np.median(odo.speed_mps), rel=0.15)
    with pytest.raises(InputError, match="GPS week"):
        read_truth(berlin_dir / "ground_truth_librsf.txt")


def test_rtklib_pos_reference(walk_dir: Path) -> None:
    truth = read_truth(walk_dir / "gnss_1730_sf.pos")
    week, tow = gps_week_tow(truth.t_gps_s[0])
    # 2025/08/28 17:30:39.749 GPST is Thursday: 4 days + 17:30:39.749 into the week
    assert tow == pytest.approx(4 * 86400 + 17 * 3600 + 30 * 60 + 39.749, abs=1e-3)
    lat, lon, h = pymap3d.ecef2geodetic(*truth.p_ecef_m[0])
    assert (lat, lon, h) == pytest.approx((40.0966916, -105.1471665, 1601.435), abs=1e-6)
    assert np.isfinite(truth.v_ecef_mps).all()


def test_imu_at_rest_reads_gravity_up_in_the_body_frame(walk_dir: Path) -> None:
    imu = read_imu_csv(walk_dir / "imu_1730_sf.csv", mounting=mounting_from_rpy((180.0, 0.0, -90.0), (0, 0, 0)))
    assert 100 * 60 < len(imu) < 100 * 300
    # the file's timestamps step by ~6 ms (the data README's "~100 Hz" is nominal): the median
    # step must match the sample count over the span, i.e. no gaps or duplicated blocks
    span_s = imu.t_gps_s[-1] - imu.t_gps_s[0]
    assert np.median(np.diff(imu.t_gps_s)) == pytest.approx(span_s / (len(imu) - 1), rel=0.15)
    # the walk starts standing still (RTK velocity ~0): specific force = +g on body up (FLU)
    f0 = imu.f_body_mps2[:100].mean(axis=0)
    assert np.linalg.norm(f0) == pytest.approx(STANDARD_GRAVITY_MPS2, rel=0.03)
    assert f0[2] > 0.98 * np.linalg.norm(f0)
    assert np.abs(imu.w_body_radps[:100].mean(axis=0)).max() < 0.02  # rad/s, gyro bias level


@pytest.mark.parametrize("content", ["", "not,a,number\n", "1.0,2.0\n"])
def test_bad_imu_csv(tmp_path: Path, content: str) -> None:
    p = tmp_path / "imu.csv"
    p.write_text(content)
    with pytest.raises(InputError):
        read_imu_csv(p)


@pytest.mark.parametrize("content", ["", "garbage\n" * 20, "     2.11           OBSERVATION DATA    M (MIXED)           RINEX VERSION / TYPE\n"])
def test_bad_rinex_obs(tmp_path: Path, content: str) -> None:
    p = tmp_path / "bad.obs"
    p.write_text(content)
    with pytest.raises(InputError):
        read_rinex_obs(p)


def test_missing_files(tmp_path: Path) -> None:
    for fn in (read_rinex_obs, read_smartloc, read_imu_csv):
        with pytest.raises(InputError, match="no such file"):
            fn(tmp_path / "missing")
