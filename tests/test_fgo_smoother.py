"""The estimator on a physically generated scenario, below the log/SPP layer.

A car drives a circle (radius 60 m, 10 m/s) in the ENU frame at Potsdamer Platz. Its IMU
(100 Hz, noise-free unless said) is derived analytically from the trajectory; ten satellites
move on straight lines at 3.9 km/s ~20 000 km away. Pseudoranges are range + Sagnac + c·dt_rx
with a drifting receiver clock and seeded Gaussian noise; Dopplers come from GTSAM's own
Doppler model at the true state (the convention the smoother must match), plus noise.
"""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pymap3d
import pytest

from fgo.carry import SETTLE_S
from fgo.factors import ecef_T_nav_pose
from fgo.keys import EpochKeys
from fgo.noise import ObservationNoise
from fgo.config import FgoConfig, SmootherConfig, SolverKind
from fgo.smoother import EpochObservations, FgoEstimator
from gnss_io.corrections import geometric_range_m
from gnss_io.frames import EnuFrame
from gnss_io.types import SPEED_OF_LIGHT_MPS, ImuSamples, OdometrySamples

C = SPEED_OF_LIGHT_MPS
ORIGIN_LLA = (52.5046, 13.3737, 74.0)
LAM = C / 1575.42e6
RADIUS_M, SPEED_MPS = 60.0, 10.0
OMEGA = SPEED_MPS / RADIUS_M
SIGMA_PR_M, SIGMA_RR_MPS = 1.0, 0.05
CLK0_S, DRIFT_SPS = 1.0e-4, 2.0e-8


class Scenario:
    def __init__(self, duration_s: float = 20.0, rate_hz: float = 10.0, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.frame = EnuFrame.from_ecef(np.array(pymap3d.geodetic2ecef(*ORIGIN_LLA)))
        self.t = 1.2e9 + np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
        az = np.deg2rad(np.linspace(0, 330, 10))
        el = np.deg2rad(np.array([15, 25, 35, 45, 55, 65, 75, 30, 50, 20]))
        dirs = np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
        self.sat0_nav = dirs * 2.0e7
        self.sat_v_nav = np.cross(dirs, [0, 0, 1.0]) * 3.9e3 / np.maximum(np.linalg.norm(np.cross(dirs, [0, 0, 1.0]), axis=1), 1e-3)[:, None]
        self.rng = rng
        self.sat_ids = np.array([f"G{j + 1:02d}" for j in range(10)])
        t_imu = 1.2e9 + np.arange(-1.0, duration_s + 1.0, 0.01)
        self.imu = self._imu(t_imu)
        self.odometry = OdometrySamples(t_imu.copy(), np.full(t_imu.size, SPEED_MPS), np.full(t_imu.size, OMEGA))

    # Trajectory (body = IMU origin, FLU, x along the velocity; the antenna at the origin).
    def pose(self, t: float) -> gtsam.Pose3:
        a = OMEGA * (t - 1.2e9)
        p = np.array([RADIUS_M * np.sin(a), RADIUS_M * (1 - np.cos(a)), 0.0])
        return gtsam.Pose3(gtsam.Rot3.Yaw(a), p)

    def velocity(self, t: float) -> np.ndarray:
        a = OMEGA * (t - 1.2e9)
        return SPEED_MPS * np.array([np.cos(a), np.sin(a), 0.0])

    def _imu(self, t: np.ndarray) -> ImuSamples:
        # Centripetal acceleration v²/R to the left (body +y), gravity reaction +g up, yaw rate.
        n = t.size
        f = np.column_stack([np.zeros(n), np.full(n, SPEED_MPS * OMEGA), np.full(n, 9.81)])
        w = np.column_stack([np.zeros(n), np.zeros(n), np.full(n, OMEGA)])
        return ImuSamples(t, f, w)

    def observations(self, i: int, with_noise: bool = True) -> EpochObservations:
        t = float(self.t[i])
        dt = t - float(self.t[0])
        sat_nav = self.sat0_nav + self.sat_v_nav * dt
        sat = self.frame.to_ecef(sat_nav)
        sat_v = self.frame.vec_to_ecef(self.sat_v_nav)
        ant = self.frame.to_ecef(self.pose(t).translation())
        clk = CLK0_S + DRIFT_SPS * dt
        n = sat.shape[0]
        pr = geometric_range_m(rx_ecef_m=ant, sat_ecef_m=sat) + C * clk + (self.rng.normal(0, SIGMA_PR_M, n) if with_noise else 0.0)
        # Doppler from GTSAM's model at the true state: with D = 0 the factor error is the modelled range rate.
        rr = np.empty(n)
        keys0, keys1 = EpochKeys(0), EpochKeys(1)
        vals = gtsam.Values()
        vals.insert(keys1.pose, self.pose(t))
        vals.insert(keys1.velocity, self.velocity(t))
        vals.insert(keys0.clock("G"), clk - DRIFT_SPS * 0.1)
        vals.insert(keys1.clock("G"), clk)
        for j in range(n):
            f = gtsam.DopplerFactorArm(keys1.pose, keys1.velocity, keys0.clock("G"), keys1.clock("G"), 0.0, LAM,
                                       sat[j], sat_v[j], ant, np.zeros(3), ecef_T_nav_pose(self.frame), np.array([0, 0, OMEGA]),
                                       0.1, 0.0, gtsam.noiseModel.Unit.Create(1))
            rr[j] = f.unwhitenedError(vals)[0]
        rr += self.rng.normal(0, SIGMA_RR_MPS, n) if with_noise else 0.0
        sys_ = np.full(n, "G", dtype="<U1")
        return EpochObservations(
            clock_system=sys_, pr_corrected_m=pr, pr_sigma_m=np.full(n, SIGMA_PR_M), sat_p_ecef_m=sat,
            doppler_clock_system=sys_, doppler_hz=-rr / LAM, wavelength_m=np.full(n, LAM), doppler_sat_p_ecef_m=sat,
            sat_v_ecef_mps=sat_v, sat_clk_drift_sps=np.zeros(n), doppler_sigma_mps=np.full(n, SIGMA_RR_MPS),
            spp_clk_m=np.array([C * clk]), sat_id=self.sat_ids[:n], doppler_sat_id=self.sat_ids[:n])


def run(sc: Scenario, config: FgoConfig, *, imu: bool = True, odometry: bool = False) -> tuple[np.ndarray, FgoEstimator]:
    est = FgoEstimator(config, ("G",), imu=sc.imu if imu else None, odometry=sc.odometry if odometry else None)
    est.prepare(sc.t)
    t0 = float(sc.t[0])
    # Start from a deliberately poor fix: 5 m off, velocity from "SPP".
    p0 = sc.frame.to_ecef(sc.pose(t0).translation() + np.array([4.0, -3.0, 2.0]))
    est.start(t0, p0, sc.frame.vec_to_ecef(sc.velocity(t0)), np.array([C * CLK0_S]), C * DRIFT_SPS, sc.observations(0))
    ks = [est.last_k]
    for i in range(1, sc.t.size):
        pred = est.predict(float(sc.t[i]))
        est.step(pred, sc.observations(i))
        ks.append(est.last_k)
    final = est.finish()
    # The estimator's navigation frame sits at its first fix: compare in the scenario's frame.
    p = sc.frame.to_nav(est.frame.to_ecef(np.array([final[k].pose.translation() for k in ks])))
    return p, est


def truth(sc: Scenario) -> np.ndarray:
    return np.array([sc.pose(float(t)).translation() for t in sc.t])


def h_rmse(p: np.ndarray, ref: np.ndarray, skip: int = 20) -> float:
    d = (p - ref)[skip:, :2]
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


NOISE = ObservationNoise(use_receiver_std=False)


def test_tightly_coupled_imu_recovers_the_circle():
    sc = Scenario(seed=1)
    p, est = run(sc, FgoConfig(obs=NOISE))
    # 10 satellites at 1 m: ~1.5 m per-epoch fixes (HDOP ~1.5); IMU + Doppler smoothing over the
    # 5 s lag averages ~50 epochs: a few decimetres. 0.5 m leaves room for geometry.
    assert h_rmse(p, truth(sc)) < 0.5
    assert est.resets == 0


def test_constant_velocity_model_without_imu():
    sc = Scenario(seed=2)
    p, est = run(sc, FgoConfig(obs=NOISE), imu=False)
    # The circle (0.17 rad/s turn, 1.7 m/s² centripetal) is not constant velocity: the model's
    # 2 m/s²/√Hz absorbs it, so the smoothing is weaker than with the IMU.
    assert h_rmse(p, truth(sc)) < 1.0
    assert est.resets == 0


def test_wheel_odometry_helps_without_imu():
    sc = Scenario(seed=3)
    p_cv, _ = run(sc, FgoConfig(obs=NOISE), imu=False)
    p_odo, _ = run(replace_rng(sc, 3), FgoConfig(obs=NOISE), imu=False, odometry=True)
    assert h_rmse(p_odo, truth(sc)) < h_rmse(p_cv, truth(sc))


def replace_rng(sc: Scenario, seed: int) -> Scenario:
    sc.rng = np.random.default_rng(seed)
    return sc


def test_batch_equals_incremental_with_a_lag_covering_the_run():
    # Same graph; a lag longer than the run means no marginalisation: ISAM2 and
    # Levenberg-Marquardt must agree up to ISAM2's relinearisation thresholds. The tightest
    # one that matters is attitude, 0.005 rad: a tilt error that small leaks g·0.005 into the
    # acceleration, 2.5 cm over 1 s; 5 cm bounds it.
    base = FgoConfig(obs=NOISE, smoother=SmootherConfig(lag_s=60.0))
    p_inc, _ = run(Scenario(seed=4), base)
    p_bat, _ = run(Scenario(seed=4), replace(base, smoother=replace(base.smoother, solver=SolverKind.BATCH)))
    assert np.max(np.linalg.norm(p_inc - p_bat, axis=1)) < 0.05


def test_fixed_lag_stays_close_to_batch():
    # With the default 5 s lag the smoother forgets old epochs; it must stay within a fraction
    # of the per-epoch noise (1 m) of the full batch solution.
    base = FgoConfig(obs=NOISE)
    p_inc, _ = run(Scenario(seed=5), base)
    p_bat, _ = run(Scenario(seed=5), replace(base, smoother=replace(base.smoother, solver=SolverKind.BATCH)))
    d = np.linalg.norm((p_inc - p_bat)[:, :2], axis=1)
    assert np.sqrt(np.mean(d**2)) < 0.2


def test_own_fixed_lag_engine_matches_gtsam_incremental_fixed_lag_smoother():
    base = FgoConfig(obs=NOISE, smoother=SmootherConfig(lag_s=3.0, update_every_s=0.0))
    p_own, _ = run(Scenario(seed=6, duration_s=12.0), base)
    p_ifl, _ = run(Scenario(seed=6, duration_s=12.0), replace(base, smoother=replace(base.smoother, solver=SolverKind.IFL)))
    # Both marginalise epochs older than 3 s (ours in 1 s chunks, GTSAM's one by one): the
    # estimates differ by how much the last ≤ 1 s of forgotten information mattered.
    d = np.linalg.norm((p_own - p_ifl)[:, :2], axis=1)
    assert np.sqrt(np.mean(d**2)) < 0.1


@pytest.mark.parametrize("every_s", [0.0, 1.0])
def test_update_batching_does_not_change_the_smoothed_answer(every_s):
    # States at every epoch: only when the smoother is updated changes. (With key states the
    # carried epochs are linearised at the prediction from the last update, so the cadence
    # moves the answer by the prediction's velocity error times <= 0.4 s: see below.)
    base = FgoConfig(obs=NOISE, smoother=SmootherConfig(update_every_s=0.5, key_interval_s=0.0))
    p_ref, _ = run(Scenario(seed=7, duration_s=10.0), base)
    p, _ = run(Scenario(seed=7, duration_s=10.0), replace(base, smoother=replace(base.smoother, update_every_s=every_s)))
    assert np.max(np.linalg.norm(p - p_ref, axis=1)) < 0.05


def test_key_states_carry_the_epochs_between_them():
    # 10 Hz with states every 0.5 s: four of five epochs are carried onto a key state. Same
    # observations, a fifth of the states: the accuracy stays in the class of per-epoch states
    # (0.07 m here: 1 m white noise averaged over the lag); carrying adds the error of the
    # key state's velocity over <= 0.4 s (a few cm), so 0.15 m.
    sc = Scenario(seed=1)
    p, est = run(sc, FgoConfig(obs=NOISE, smoother=SmootherConfig(key_interval_s=0.5)))
    assert h_rmse(p, truth(sc)) < 0.15
    # every epoch of the first SETTLE_S after the start is a key state, then one per 0.5 s
    rel = sc.t - sc.t[0]
    settling = int(np.sum(rel < SETTLE_S - 1e-6))
    after = np.floor((rel[settling:] - rel[settling - 1]) / 0.5 + 1e-6)  # 0: carried onto the last settling epoch
    assert est.key_states == settling + len(np.unique(after[after >= 1]))
    assert est.resets == 0


def test_key_interval_leaves_one_hz_epochs_alone():
    # Epochs 1 s apart are all key states: the same graph, the same numbers to the last bit.
    p_every, _ = run(Scenario(seed=2, rate_hz=1.0, duration_s=30.0), FgoConfig(obs=NOISE, smoother=SmootherConfig(key_interval_s=0.0)))
    p_key, est = run(Scenario(seed=2, rate_hz=1.0, duration_s=30.0), FgoConfig(obs=NOISE, smoother=SmootherConfig(key_interval_s=0.5)))
    np.testing.assert_array_equal(p_key, p_every)
    assert est.key_states == 31


def test_receiver_clock_jump_is_absorbed():
    # A 1 ms receiver clock step (as some receivers steer) at epoch 100 must not derail the run.
    sc = Scenario(seed=8)
    orig = sc.observations

    def jumped(i, with_noise=True):
        o = orig(i, with_noise)
        if i >= 100:
            o = replace(o, pr_corrected_m=o.pr_corrected_m + C * 1e-3, spp_clk_m=o.spp_clk_m + C * 1e-3)
        return o

    sc.observations = jumped
    p, est = run(sc, FgoConfig(obs=NOISE))
    assert est.clock_jumps == 1
    assert h_rmse(p, truth(sc)) < 0.5
