"""Scenario-level behaviour: determinism, labels, presets, sensors, real broadcast skies."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gnss_io.log import read_log, write_log
from gnss_io.sim.imu import ImuErrorParams, corrupt_imu
from gnss_io.sim.presets import PRESETS, get_preset
from gnss_io.sim.scenario import SimConfig, simulate
from gnss_io.sim.signal import code_multipath_m, noise_scale
from gnss_io.types import OBS_COLUMNS, GlonassEphemeris, gps_seconds


@pytest.fixture(scope="module")
def urban():
    return simulate(SimConfig(preset="urban", duration_s=60.0, seed=21))


def test_same_seed_gives_identical_files(tmp_path):
    cfg = SimConfig(preset="urban", duration_s=15.0, seed=3)
    a, b = simulate(cfg), simulate(cfg)
    for c in OBS_COLUMNS:
        np.testing.assert_array_equal(getattr(a.log.obs, c), getattr(b.log.obs, c))
    write_log(tmp_path / "a.mcap", a.log)
    write_log(tmp_path / "b.mcap", b.log)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_another_seed_gives_another_drive():
    a = simulate(SimConfig(preset="urban", duration_s=15.0, seed=3))
    b = simulate(SimConfig(preset="urban", duration_s=15.0, seed=4))
    assert not np.array_equal(a.log.truth.p_ecef_m, b.log.truth.p_ecef_m)
    assert a.log.obs.n_obs != b.log.obs.n_obs or not np.array_equal(a.log.obs.pr_m, b.log.obs.pr_m)


def test_labels_follow_mask_and_threshold(urban):
    lab, det = urban.log.labels, urban.details
    thr = urban.config.signal or get_preset("urban").signal
    blocked = det.blocked
    assert np.array_equal(lab.nlos == 0, ~blocked)
    big = np.abs(lab.pr_error_m) > thr.label_threshold_m
    assert np.array_equal(lab.nlos == 1, blocked & big)
    assert np.array_equal(lab.nlos == -1, blocked & ~big)
    assert (lab.nlos == -1).mean() < 0.01  # masked yet accurate is rare
    # labels are aligned row by row with the observations
    np.testing.assert_array_equal(lab.sat_id, urban.log.obs.sat_id)
    np.testing.assert_array_equal(lab.t_gps_s, urban.log.obs.t_gps_s)


def test_pr_error_is_the_sum_of_the_error_terms(urban):
    det, lab = urban.details, urban.log.labels
    expect = (det.iono_true_m - det.iono_model_m) + (det.tropo_true_m - det.tropo_model_m) + det.path_error_m + det.code_noise_m
    np.testing.assert_allclose(lab.pr_error_m, expect, atol=1e-5)


def test_nlos_signals_are_weaker_and_later(urban):
    lab, obs, det = urban.log.labels, urban.log.obs, urban.details
    los, nlos = lab.nlos == 0, lab.nlos == 1
    assert np.median(obs.cn0_dbhz[nlos]) < np.median(obs.cn0_dbhz[los]) - 6.0
    # without the (common-mode) atmosphere residual: LOS errors centre on 0, NLOS are delays
    signal_err = lab.pr_error_m - (det.iono_true_m - det.iono_model_m) - (det.tropo_true_m - det.tropo_model_m)
    assert np.median(signal_err[nlos]) > 5.0
    assert abs(np.median(signal_err[los])) < 0.3
    assert obs.cn0_dbhz.min() >= (urban.config.signal or get_preset("urban").signal).track_threshold_dbhz


def test_carrier_lock_restarts_with_lli(urban):
    obs, det = urban.log.obs, urban.details
    order = np.lexsort((det.epoch, obs.sat_id))
    sat, ep = obs.sat_id[order], det.epoch[order]
    lli, lock = obs.lli[order], obs.lock_s[order]
    same = sat[1:] == sat[:-1]
    switched = same & (det.nlos[order][1:] != det.nlos[order][:-1])
    assert switched.any()
    assert np.all(lli[1:][switched] == 1)  # LOS <-> NLOS switches lose lock
    assert np.all(lock[1:][switched] == 0.0)
    steady = same & (ep[1:] - ep[:-1] == 1) & (lli[1:] == 0)
    np.testing.assert_allclose(lock[1:][steady] - lock[:-1][steady], 0.1, atol=1e-9)


def test_code_multipath_envelope():
    chip, d = 293.05, 0.2
    alpha = np.full(5, 0.5)
    delay = np.array([10.0, 29.0, 100.0, 293.05, 400.0])
    in_phase = code_multipath_m(alpha, delay, np.zeros(5), np.full(5, chip), d)
    # in phase: α·min(δ, d/2 chip)/(1 + α) up to the plateau, zero beyond 1 + d/2 chips
    np.testing.assert_allclose(in_phase[:3], 0.5 * np.minimum(delay[:3], 29.305) / 1.5)
    assert in_phase[4] == 0.0 and 0 < in_phase[3] < in_phase[2]
    assert np.all(code_multipath_m(alpha, delay, np.full(5, np.pi), np.full(5, chip), d)[:4] < 0)
    assert noise_scale(np.array([45.0, 25.0])) == pytest.approx([1.0, 10.0])


def test_imu_noise_has_the_stated_density():
    n, rate = 200_000, 100.0
    t = np.arange(n) / rate
    p = replace(ImuErrorParams(), accel_bias_rw_mps3_rthz=0.0, gyro_bias_rw_radps2_rthz=0.0)
    imu, err = corrupt_imu(t, np.zeros((n, 3)), np.zeros((n, 3)), p, np.random.default_rng(0))
    # white part: σ = density·√rate (2e5 samples: the std is known to 0.2 %)
    np.testing.assert_allclose((imu.f_body_mps2 - err.accel_bias_mps2).std(axis=0),
                               p.accel_noise_density_mps2_rthz * np.sqrt(rate), rtol=0.01)
    np.testing.assert_allclose((imu.w_body_radps - err.gyro_bias_radps).std(axis=0),
                               p.gyro_noise_density_radps_rthz * np.sqrt(rate), rtol=0.01)


def test_imu_bias_random_walk_grows_as_sqrt_time():
    n, rate, runs = 6000, 100.0, 400
    t = np.arange(n) / rate
    p = replace(ImuErrorParams(), accel_turn_on_bias_mps2=0.0, gyro_turn_on_bias_radps=0.0)
    rng = np.random.default_rng(1)
    end = np.array([corrupt_imu(t, np.zeros((n, 3)), np.zeros((n, 3)), p, rng)[1].gyro_bias_radps[-1] for _ in range(runs)])
    # after 60 s: σ = q·√60; 1200 samples know σ to ±4 % (2σ)
    assert end.std() == pytest.approx(p.gyro_bias_rw_radps2_rthz * np.sqrt(60.0), rel=0.08)


@pytest.mark.parametrize("name, lo, hi", [("open_sky", 0.0, 0.0), ("suburban", 0.0, 0.10),
                                          ("urban", 0.10, 0.32), ("deep_urban", 0.25, 0.60)])
def test_preset_nlos_fraction_band(name, lo, hi):
    """One 120 s drive per preset (2 Hz); the tuned means over seeds are in docs/simulator.md."""
    res = simulate(SimConfig(preset=name, duration_s=120.0, seed=1, rate_hz=2.0))
    frac = float(np.mean(res.log.labels.nlos == 1))
    assert lo <= frac <= hi


def test_every_preset_has_a_summary_for_the_help():
    assert set(PRESETS) == {"open_sky", "suburban", "urban", "deep_urban"}
    assert all(len(p.summary) > 40 for p in PRESETS.values())


def test_real_broadcast_sky_of_berlin(berlin_dir, tmp_path):
    """With the day's broadcast files, origin and start time of the smartLoc drive, the open-sky
    simulation sees exactly the satellites the real u-blox receiver tracked at its first epoch
    (RINEX header of Berlin_Potsdamer_Platz.obs, 11:10:41.7 GPST, SBAS aside)."""
    nav = (berlin_dir / "brdc1580.16n", berlin_dir / "brdc1580.16g")
    cfg = SimConfig(preset="open_sky", duration_s=5.0, seed=2, nav_paths=nav, origin_lla=(52.5046, 13.3737, 74.0),
                    start_gps_s=float(gps_seconds(1900, 126641.7)))
    res = simulate(cfg)
    write_log(tmp_path / "b.mcap", res.log)
    log = read_log(tmp_path / "b.mcap")
    first = log.obs.epoch(0)
    real = {"G12", "R20", "R02", "G19", "G32", "R01", "R10", "R21", "R19", "G14", "R11", "G06",
            "R09", "G24", "G17", "G02", "G25", "G29"}
    assert set(first.sat_id.tolist()) == real
    glo = [r for r in log.ephemerides if isinstance(r, GlonassEphemeris)]
    assert glo and all(-7 <= r.freq_slot <= 6 for r in glo)
    k = (first.freq_hz[first.system == "R"] - 1602e6) / 0.5625e6
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    assert log.info.leap_seconds == 17


def test_unknown_preset_and_bad_rate_are_input_errors():
    from plumbing.errors import InputError

    with pytest.raises(InputError, match="preset"):
        simulate(SimConfig(preset="moon"))
    with pytest.raises(InputError, match="rate"):
        simulate(SimConfig(rate_hz=7.0))


def test_start_outside_the_navigation_file_is_an_input_error(berlin_dir):
    from plumbing.errors import InputError

    with pytest.raises(InputError, match="no ephemeris"):
        simulate(SimConfig(nav_paths=(berlin_dir / "brdc1580.16n",), start_gps_s=float(gps_seconds(1950, 0.0))))


def test_geojson_city_end_to_end(tmp_path):
    """A 5 × 5 block GeoJSON town (25 m buildings, road centre lines) drives and labels."""
    import json

    import pymap3d

    origin = (50.7753, 6.0839, 170.0)

    def ll(e, n):
        lat, lon, _ = pymap3d.enu2geodetic(e, n, 0.0, *origin)
        return [float(lon), float(lat)]

    feats = []
    pitch, street = 80.0, 20.0
    grid = np.arange(-2, 3) * pitch
    for x in grid[:-1]:
        for y in grid[:-1]:
            x0, y0, x1, y1 = x + street / 2, y + street / 2, x + pitch - street / 2, y + pitch - street / 2
            ring = [ll(x0, y0), ll(x1, y0), ll(x1, y1), ll(x0, y1), ll(x0, y0)]
            feats.append({"type": "Feature", "properties": {"height": 25.0},
                          "geometry": {"type": "Polygon", "coordinates": [ring]}})
    for c in grid:
        feats.append({"type": "Feature", "properties": {"highway": "primary"},
                      "geometry": {"type": "LineString", "coordinates": [ll(c, v) for v in grid]}})
        feats.append({"type": "Feature", "properties": {"highway": "primary"},
                      "geometry": {"type": "LineString", "coordinates": [ll(v, c) for v in grid]}})
    path = tmp_path / "town.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    res = simulate(SimConfig(preset="urban", duration_s=30.0, seed=1, rate_hz=2.0, buildings_path=path,
                             origin_lla=origin))
    assert len(res.city.footprints_enu_m) == 16
    assert np.abs(res.trajectory.p_nav_m[:, :2]).max() <= 160.0 + 3.0  # on the roads of the town
    lab = res.log.labels
    assert 0.05 < float(np.mean(lab.nlos == 1)) < 0.8
    assert res.log.info.source_files == (str(path),)


def test_shadowed_share_follows_the_elevation_law():
    """Near-receiver shadowing: the share of shadowed candidate signals at each elevation is
    p(el) = p_h + (p_z − p_h)·sin(el). 600 s × 30 satellites with a 3 s correlation time give
    ~3 000 independent samples, ~750 per 20° band: each band's share is known to ±0.05 (3σ)."""
    from gnss_io.sim.signal import SignalParams, shadowing_loss_db

    p = SignalParams(shadow_share_horizon=0.6, shadow_share_zenith=0.1, shadow_depth_db=9.0)
    n_sat, n_ep = 30, 600
    sat, ep = (a.ravel() for a in np.meshgrid(np.arange(n_sat), np.arange(n_ep), indexing="ij"))
    el = np.radians(np.linspace(5.0, 85.0, n_sat))[sat]
    loss = shadowing_loss_db(sat, ep, el, n_sat, n_ep, 1.0, p, np.random.default_rng(4))
    assert loss.min() == 0.0 and np.all(loss[loss > 0] >= 1.0)
    for lo in (0.0, 20.0, 40.0, 60.0):
        band = (el >= np.radians(lo)) & (el < np.radians(lo + 20.0))
        expect = np.mean(p.shadow_share_horizon + (p.shadow_share_zenith - p.shadow_share_horizon) * np.sin(el[band]))
        assert np.mean(loss[band] > 0) == pytest.approx(expect, abs=0.05)
    assert np.median(loss[loss > 0]) == pytest.approx(p.shadow_depth_db, abs=0.5)


def test_shadowing_lowers_los_cn0_and_is_absent_in_open_sky(urban):
    det, obs, lab = urban.details, urban.log.obs, urban.log.labels
    shadowed = det.shadow_loss_db > 0
    assert 0.1 < shadowed.mean() < 0.6
    los = lab.nlos == 0
    # same elevations, shadowed vs free line of sight: weaker by about the median depth
    mid = los & (det.el_rad > np.radians(30)) & (det.el_rad < np.radians(50))
    gap = np.median(obs.cn0_dbhz[mid & ~shadowed]) - np.median(obs.cn0_dbhz[mid & shadowed])
    assert 4.0 < gap < 12.0
    sky = simulate(SimConfig(preset="open_sky", duration_s=10.0, seed=1))
    assert np.all(sky.details.shadow_loss_db == 0.0)
