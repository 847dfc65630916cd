"""Factor construction: GNSS factor conventions, the linear clock model, IMU and odometry helpers."""

from __future__ import annotations

import gtsam
import numpy as np
import pymap3d
import pytest

from fgo.factors import (
    ImuGrid,
    add_doppler_factors,
    add_pseudorange_factors,
    clock_dynamics_factors,
    ecef_T_nav_pose,
    imu_params,
    level_attitude_rad,
    normal_gravity_mps2,
    odometry_increment,
    preintegrate_imu,
)
from fgo.keys import ZERO_CLOCK_KEY, EpochKeys
from fgo.noise import ClockNoise, ImuNoise, ObservationNoise, RobustKernel, observation_model
from gnss_io.corrections import geometric_range_m
from gnss_io.frames import EnuFrame
from gnss_io.types import SPEED_OF_LIGHT_MPS, OdometrySamples

C = SPEED_OF_LIGHT_MPS
ORIGIN_LLA = (52.5046, 13.3737, 74.0)
MM = 1e-3  # 1 millimetre


@pytest.fixture()
def frame() -> EnuFrame:
    return EnuFrame.from_ecef(np.array(pymap3d.geodetic2ecef(*ORIGIN_LLA)))


def test_pseudorange_factor_is_zero_for_a_consistent_measurement(frame):
    # rho = |sat - antenna| + Sagnac + c*dt_rx: the factor error must vanish (GTSAM convention).
    sat = frame.to_ecef(np.array([[4e6, 9e6, 2.0e7], [-8e6, 1e6, 1.9e7]]))
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.4, 0.02, -0.01), np.array([120.0, -40.0, 2.0]))
    lever = np.array([0.3, 0.0, 0.9])
    antenna = frame.to_ecef(pose.translation() + pose.rotation().matrix() @ lever)
    dt_rx = 2.0e-4
    rho = geometric_range_m(rx_ecef_m=antenna, sat_ecef_m=sat) + C * dt_rx
    graph = gtsam.NonlinearFactorGraph()
    k = EpochKeys(0)
    add_pseudorange_factors(graph, k.pose, [k.clock("G")] * 2, rho, sat, np.ones(2), lever, ecef_T_nav_pose(frame),
                            ObservationNoise())
    values = gtsam.Values()
    values.insert(k.pose, pose)
    values.insert(k.clock("G"), dt_rx)
    for i in range(graph.size()):
        assert abs(graph.at(i).unwhitenedError(values)[0]) < MM
    # One metre of extra range shows up as one metre of error.
    values.update(k.clock("G"), dt_rx + 1.0 / C)
    assert graph.at(0).unwhitenedError(values)[0] == pytest.approx(1.0, abs=MM)


def test_doppler_factor_reads_the_drift_state(frame):
    # A satellite approaching at 500 m/s gives a positive Doppler of 500/λ Hz (RINEX sign); a
    # receiver drift d adds c·d to the range rate: the factor must read d from the drift key.
    lam = C / 1575.42e6
    sat = frame.to_ecef(np.array([[0.0, 0.0, 2.0e7]]))
    los = (sat[0] - frame.origin_ecef_m) / np.linalg.norm(sat[0] - frame.origin_ecef_m)
    sat_v = -500.0 * los[None, :]
    drift_sps = 3e-8
    k = EpochKeys(1)
    graph = gtsam.NonlinearFactorGraph()
    doppler = (500.0 - C * drift_sps) / lam
    add_doppler_factors(graph, k, np.array([doppler]), np.array([lam]), sat, sat_v, np.zeros(1), frame.origin_ecef_m,
                        np.zeros(3), np.zeros(3), np.array([0.1]), ecef_T_nav_pose(frame), ObservationNoise())
    values = gtsam.Values()
    values.insert(k.pose, gtsam.Pose3())
    values.insert(k.velocity, np.zeros(3))
    values.insert(ZERO_CLOCK_KEY, 0.0)
    values.insert(k.drift, drift_sps)
    # Residual = modelled range rate (−500 + c·d + Sagnac rate ~1e-3 m/s) − (−λ·D) ≈ 0.
    assert abs(graph.at(0).unwhitenedError(values)[0]) < 0.01
    values.update(k.drift, 0.0)
    assert graph.at(0).unwhitenedError(values)[0] == pytest.approx(-C * drift_sps, abs=0.01)


def test_clock_factor_is_exact_at_any_linearisation_point():
    # The linear clock factor must give the same error whatever point it was expressed at.
    k0, k1 = EpochKeys(0), EpochKeys(1)
    clock = ClockNoise()
    dt = 0.2

    def vals(b0, b1, d0, d1):
        v = gtsam.Values()
        v.insert(k0.clock("G"), b0)
        v.insert(k1.clock("G"), b1)
        v.insert(k0.drift, d0)
        v.insert(k1.drift, d1)
        return v

    lin_a = vals(0.0, 0.0, 0.0, 0.0)
    lin_b = vals(1.3e-4, 1.30002e-4, 1.0e-7, 1.1e-7)
    test_point = vals(2.0e-4, 2.0e-4 + 0.2 * 5e-8 + 3e-9, 5e-8, 5e-8)
    fa = clock_dynamics_factors(k0, k1, ("G",), dt, clock, lin_a)
    fb = clock_dynamics_factors(k0, k1, ("G",), dt, clock, lin_b)
    sigma_b = np.sqrt(clock.q_bias_s2_per_s * dt)
    for a, b in zip(fa, fb):
        assert a.error(test_point) == pytest.approx(b.error(test_point), rel=1e-9)
    # The bias row's whitened residual is (3e-9 s) / sigma_b.
    assert 2 * fa[1].error(test_point) == pytest.approx((3e-9 / sigma_b) ** 2, rel=1e-6)


def test_odometry_increment_of_a_circular_arc():
    # 10 m/s and 0.5 rad/s for 1 s: heading +0.5 rad, chord 2R·sin(θ/2) at θ/2 from the start heading.
    t = np.linspace(0.0, 2.0, 201)
    odo = OdometrySamples(t, np.full(t.size, 10.0), np.full(t.size, 0.5))
    dyaw, dp, speed = odometry_increment(odo, 0.5, 1.5)
    radius, theta = 10.0 / 0.5, 0.5
    chord = 2 * radius * np.sin(theta / 2)
    assert dyaw == pytest.approx(theta, abs=1e-9)
    np.testing.assert_allclose(dp, [chord * np.cos(theta / 2), chord * np.sin(theta / 2), 0.0], atol=2 * MM)
    assert speed == pytest.approx(10.0)


def test_imu_grid_matches_direct_preintegration():
    rng = np.random.default_rng(3)
    t = 100.0 + np.arange(0, 2.0, 0.01) + rng.uniform(-1e-3, 1e-3, 200)
    fw = np.column_stack([rng.normal(0, 0.3, (200, 2)), 9.81 + rng.normal(0, 0.3, 200), rng.normal(0, 0.05, (200, 3))])
    epochs = np.array([100.25, 100.5, 100.75])
    params = imu_params(ImuNoise(), 9.81)
    direct = preintegrate_imu(gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias()),
                              t, fw, 100.25, 100.75)
    grid = ImuGrid.build(t, fw, epochs)
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    assert grid.integrate(pim, 100.25, 100.75)
    # The grid also cuts at the middle epoch 100.5: a different piece boundary moves the
    # midpoint rule by O(dt² · measurement change), ~1e-7 m here; 1 µm bounds it.
    np.testing.assert_allclose(pim.deltaPij(), direct.deltaPij(), atol=1e-6)
    np.testing.assert_allclose(pim.deltaVij(), direct.deltaVij(), atol=1e-5)
    assert pim.deltaTij() == pytest.approx(0.5)
    # A time that is not a cut point is refused (the caller falls back to direct integration).
    assert not grid.integrate(gtsam.PreintegratedCombinedMeasurements(params), 100.3, 100.75)


def test_level_attitude_from_gravity():
    roll, pitch = 0.1, -0.2
    R = gtsam.Rot3.Ypr(0.7, pitch, roll).matrix()
    f_body = R.T @ np.array([0.0, 0.0, 9.81])  # at rest the IMU reads +g up, in body axes
    r, p = level_attitude_rad(f_body)
    assert r == pytest.approx(roll, abs=1e-9) and p == pytest.approx(pitch, abs=1e-9)


# WGS 84 defining normal gravity at the equator and at the poles (NIMA TR8350.2, Table 3.4).
@pytest.mark.parametrize("lat_deg, g", [(0.0, 9.7803253359), (90.0, 9.8321849378), (-90.0, 9.8321849378)])
def test_normal_gravity_table(lat_deg, g):
    assert normal_gravity_mps2(np.deg2rad(lat_deg), 0.0) == pytest.approx(g, abs=1e-6)


def test_receiver_std_takes_precedence_and_the_floor_grows_at_low_elevation():
    noise = ObservationNoise(pr_floor_m=0.7)
    el = np.deg2rad(np.array([90.0, 30.0, 30.0]))
    s = noise.pr_rule(el, np.array([45.0, 45.0, 45.0]), np.array([0.3, 0.3, np.nan]))
    assert s[0] == pytest.approx(np.hypot(0.3, 0.7))
    assert s[1] == pytest.approx(np.hypot(0.3, 1.4))
    assert s[2] == pytest.approx(noise.pr_sigma_zenith_m / 0.5)  # no receiver std: the el/C/N0 model


def test_robust_models_are_cached_per_kernel():
    a = observation_model(2.0, ObservationNoise())
    b = observation_model(2.0, ObservationNoise(robust=RobustKernel.CAUCHY))
    assert a is observation_model(2.001, ObservationNoise())  # rounded to 1.2 % steps
    assert a is not b
