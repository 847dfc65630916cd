"""Epochs carried onto a key state (fgo.carry), refereed by GTSAM's own factors.

At the linearisation point, the merged factors on the key state must give, per signal, the
weighted mean of the residuals that GTSAM's per-epoch factors give at the epochs' own
(predicted) states; that is what makes carrying the same least-squares problem to first order.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pymap3d
import pytest

from fgo.carry import CarryBucket, KeyAnchor, carried_rows, carry_state
from fgo.engines import EpochState
from fgo.factors import add_doppler_factors, add_pseudorange_factors, ecef_T_nav_pose
from fgo.keys import ZERO_CLOCK_KEY, EpochKeys
from fgo.noise import ObservationNoise
from fgo.smoother import EpochObservations
from gnss_io.corrections import geometric_range_m
from gnss_io.frames import EnuFrame
from gnss_io.types import SPEED_OF_LIGHT_MPS

C = SPEED_OF_LIGHT_MPS
LAM = C / 1575.42e6
LEVER = np.array([0.6, -0.3, 1.4])  # antenna in the body frame, m
NOISE = ObservationNoise(use_receiver_std=False)
FRAME = EnuFrame.from_ecef(np.array(pymap3d.geodetic2ecef(52.5046, 13.3737, 74.0)))


def _state(t: float, yaw: float, p: np.ndarray, v: np.ndarray, clk_s: float, drift: float) -> EpochState:
    return EpochState(t, gtsam.Pose3(gtsam.Rot3.Ypr(yaw, 0.02, -0.01), p), np.asarray(v, dtype=float), None,
                      np.array([clk_s, clk_s + 3e-8]), drift)


def _drive():
    """A key state A and predictions 0.1 … 0.4 s later: 12 m/s, turning at 0.3 rad/s, accelerating."""
    a = _state(0.0, 0.7, np.array([10.0, -5.0, 1.0]), [12 * np.cos(0.7), 12 * np.sin(0.7), 0.1], 1e-4, 2e-8)
    preds = []
    for dt in (0.1, 0.2, 0.3, 0.4):
        yaw = 0.7 + 0.3 * dt
        speed = 12 + 1.5 * dt
        p = a.pose.translation() + np.array([12 * dt * np.cos(0.7 + 0.15 * dt), 12 * dt * np.sin(0.7 + 0.15 * dt), 0.04 * dt])
        preds.append(_state(dt, yaw, p, [speed * np.cos(yaw), speed * np.sin(yaw), 0.1], 1e-4 + 2e-8 * dt, 2e-8))
    return a, preds


def _satellites(t: float, n: int = 7):
    az = np.deg2rad(np.linspace(10, 330, n))
    el = np.deg2rad(np.linspace(15, 75, n))
    dirs = np.column_stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)])
    v_nav = np.cross(dirs, [0.0, 0.0, 1.0]) * 3.9e3
    v_nav /= np.maximum(np.linalg.norm(np.cross(dirs, [0.0, 0.0, 1.0]), axis=1), 1e-3)[:, None]
    v_nav += 0.5 * t * np.cross(dirs, v_nav) / 2.0e4  # a little acceleration
    p_nav = dirs * 2.0e7 + v_nav * t
    return FRAME.to_ecef(p_nav), FRAME.vec_to_ecef(v_nav)


def _antenna(st: EpochState) -> np.ndarray:
    return FRAME.to_ecef(st.pose.translation() + st.pose.rotation().matrix() @ LEVER)


def _observations(st: EpochState, rng) -> EpochObservations:
    sat, sat_v = _satellites(st.t_gps_s)
    n = sat.shape[0]
    sys_ = np.array(["G", "G", "G", "E", "E", "G", "E"][:n])
    clk = np.where(sys_ == "G", st.clk_s[0], st.clk_s[1])
    # Deliberate residuals of metres (pseudorange) and decimetres per second (Doppler).
    pr = geometric_range_m(rx_ecef_m=_antenna(st), sat_ecef_m=sat) + C * clk + rng.normal(0, 3.0, n)
    return EpochObservations(
        clock_system=sys_, pr_corrected_m=pr, pr_sigma_m=rng.uniform(1.0, 4.0, n), sat_p_ecef_m=sat,
        doppler_clock_system=sys_, doppler_hz=rng.normal(0, 500.0, n), wavelength_m=np.full(n, LAM),
        doppler_sat_p_ecef_m=sat, sat_v_ecef_mps=sat_v, sat_clk_drift_sps=np.full(n, 1e-11),
        doppler_sigma_mps=rng.uniform(0.05, 0.2, n), spp_clk_m=np.full(2, np.nan),
        sat_id=np.array([f"S{j:02d}" for j in range(n)]), doppler_sat_id=np.array([f"S{j:02d}" for j in range(n)]))


def _values(keys: EpochKeys, st: EpochState) -> gtsam.Values:
    v = gtsam.Values()
    v.insert(keys.pose, st.pose)
    v.insert(keys.velocity, st.v_nav_mps)
    v.insert(j=keys.clock("G"), c=float(st.clk_s[0]))
    v.insert(j=keys.clock("E"), c=float(st.clk_s[1]))
    v.insert(j=keys.drift, c=float(st.drift_sps))
    v.insert(j=ZERO_CLOCK_KEY, c=0.0)
    return v


OMEGA = np.array([0.01, -0.02, 0.3])
GRAVITY = np.array([0.0, 0.0, -9.81])


def _factor_errors(st: EpochState, keys: EpochKeys, pr, dop) -> tuple[np.ndarray, np.ndarray]:
    """GTSAM's unwhitened errors of factors built from rows ``pr``/``dop`` at the state ``st``."""
    g = gtsam.NonlinearFactorGraph()
    clock_keys = [keys.clock(s) for s in pr.clock_system.tolist()]
    add_pseudorange_factors(g, keys.pose, clock_keys, pr.pr_m, pr.sat_p_ecef_m, pr.sigma_m, pr.lever_body_m,
                            ecef_T_nav_pose(FRAME), NOISE)
    m = g.size()
    add_doppler_factors(g, keys, dop.doppler_hz, dop.wavelength_m, dop.sat_p_ecef_m, dop.sat_v_ecef_mps,
                        dop.sat_clk_drift_sps, dop.rx_nominal_ecef_m, LEVER, dop.omega_body_radps, dop.sigma_mps,
                        ecef_T_nav_pose(FRAME), NOISE)
    vals = _values(keys, st)
    err = np.array([g.at(i).unwhitenedError(vals)[0] for i in range(g.size())])
    return err[:m], err[m:]


def test_merged_factors_give_the_weighted_mean_of_the_epochs_residuals():
    rng = np.random.default_rng(4)
    a, preds = _drive()
    keys = EpochKeys(3)
    bucket = CarryBucket(KeyAnchor(3, a))
    per_epoch_pr, per_epoch_d, w_pr, w_d = [], [], [], []
    for st in [a, *preds]:
        obs = _observations(st, rng)
        rows = carried_rows(a, st, obs, clock_index=np.where(obs.clock_system == "G", 0, 1),
                            antenna_ecef_m=_antenna(st), omega_body_radps=OMEGA, lever_body_m=LEVER,
                            R_ecef_nav=FRAME.R_ecef_nav, use_doppler=True, gravity_nav_mps2=GRAVITY)
        bucket.add(rows)
        # The referee: GTSAM's factors for the epoch at its own state.
        single = CarryBucket(KeyAnchor(9, st))
        single.add(carried_rows(st, st, obs, clock_index=None, antenna_ecef_m=_antenna(st), omega_body_radps=OMEGA,
                                lever_body_m=LEVER, R_ecef_nav=FRAME.R_ecef_nav, use_doppler=True))
        e_pr, e_d = _factor_errors(st, keys, *single.merged(FRAME.R_ecef_nav, LEVER))
        per_epoch_pr.append(e_pr)
        per_epoch_d.append(e_d)
        w_pr.append(1 / obs.pr_sigma_m**2)
        w_d.append(1 / obs.doppler_sigma_mps**2)
    pr, dop = bucket.merged(FRAME.R_ecef_nav, LEVER)
    e_pr, e_d = _factor_errors(a, keys, pr, dop)
    want_pr = np.sum(np.array(w_pr) * np.array(per_epoch_pr), axis=0) / np.sum(w_pr, axis=0)
    want_d = np.sum(np.array(w_d) * np.array(per_epoch_d), axis=0) / np.sum(w_d, axis=0)
    assert np.all(np.abs(want_pr) > 0.05)  # the test has residuals to compare
    # Pseudorange: 1 mm (the range's curvature over the 0.4 s of satellite motion is below that).
    np.testing.assert_allclose(e_pr, want_pr, atol=1e-3)
    # Doppler: 2 mm/s, a small fraction of the 0.05-0.2 m/s sigmas (the Sagnac-rate term of the
    # rows' geometry is left out of the merge, ~1e-4 m/s).
    np.testing.assert_allclose(e_d, want_d, atol=2e-3)
    np.testing.assert_allclose(pr.sigma_m, 1 / np.sqrt(np.sum(w_pr, axis=0)))


def test_key_state_own_epoch_goes_in_unchanged():
    rng = np.random.default_rng(5)
    a, _ = _drive()
    obs = _observations(a, rng)
    bucket = CarryBucket(KeyAnchor(0, a))
    bucket.add(carried_rows(a, a, obs, clock_index=None, antenna_ecef_m=_antenna(a), omega_body_radps=OMEGA,
                            lever_body_m=LEVER, R_ecef_nav=FRAME.R_ecef_nav, use_doppler=True))
    pr, dop = bucket.merged(FRAME.R_ecef_nav, LEVER)
    np.testing.assert_array_equal(pr.pr_m, obs.pr_corrected_m)
    np.testing.assert_array_equal(dop.doppler_hz, obs.doppler_hz)
    np.testing.assert_array_equal(pr.lever_body_m, LEVER)


def test_carried_state_follows_the_key_state():
    a, preds = _drive()
    moved = EpochState(a.t_gps_s, a.pose.compose(gtsam.Pose3(gtsam.Rot3.Yaw(0.01), np.array([0.5, -0.2, 0.1]))),
                       a.v_nav_mps + 0.3, None, a.clk_s + 1e-9, a.drift_sps + 1e-10)
    st = carry_state(moved, a, preds[-1])
    # The antenna of the carried state is where the carried pseudorange factor puts it.
    lever = a.pose.rotation().matrix().T @ (_antenna_nav(preds[-1]) - a.pose.translation())
    np.testing.assert_allclose(_antenna_nav(st), moved.pose.translation() + moved.pose.rotation().matrix() @ lever + 0.3 * preds[-1].t_gps_s,
                               atol=1e-9)
    np.testing.assert_allclose(st.v_nav_mps, preds[-1].v_nav_mps + 0.3)
    np.testing.assert_allclose(st.clk_s, preds[-1].clk_s + 1e-9, rtol=0, atol=1e-18)


def _antenna_nav(st: EpochState) -> np.ndarray:
    return st.pose.translation() + st.pose.rotation().matrix() @ LEVER


def test_carried_state_is_the_imu_integration_from_the_key_estimate():
    # GTSAM's preintegration as the referee: predicting from A and carrying to K's estimate must
    # equal predicting from K's estimate (same IMU, same bias).
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    bias = gtsam.imuBias.ConstantBias(np.array([0.02, -0.01, 0.03]), np.array([1e-3, 0.0, -2e-3]))
    pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
    for i in range(40):  # 0.4 s at 100 Hz: turning, braking, a little pitch
        pim.integrateMeasurement(np.array([-1.5, 1.2 + 0.01 * i, 9.9]), np.array([0.02, -0.01, 0.3]), 0.01)
    a, _ = _drive()
    a = EpochState(a.t_gps_s, a.pose, a.v_nav_mps, bias, a.clk_s, a.drift_sps)
    nav = pim.predict(gtsam.NavState(a.pose, a.v_nav_mps), bias)
    pred = EpochState(0.4, nav.pose(), np.asarray(nav.velocity()), bias, a.clk_s, a.drift_sps)
    k = EpochState(0.0, a.pose.compose(gtsam.Pose3(gtsam.Rot3.Ypr(0.02, -0.01, 0.005), np.array([0.8, -0.4, 0.2]))),
                   a.v_nav_mps + np.array([0.3, -0.2, 0.05]), bias, a.clk_s, a.drift_sps)
    want = pim.predict(gtsam.NavState(k.pose, k.v_nav_mps), bias)
    got = carry_state(k, a, pred, params.n_gravity)
    np.testing.assert_allclose(got.pose.translation(), want.pose().translation(), atol=1e-9)
    np.testing.assert_allclose(got.v_nav_mps, want.velocity(), atol=1e-9)
    np.testing.assert_allclose(got.pose.rotation().matrix(), want.pose().rotation().matrix(), atol=1e-12)


def test_updates_end_at_a_key_states_last_epoch(monkeypatch):
    # With key states the smoother updates at the carried epoch before the key state that the
    # update would be due at, so each key state's rows go in once, one factor per signal: an
    # update at the key state itself would add its own epoch's rows, then the carried epochs'
    # as a second factor per signal (FgoEstimator._update_ends_bucket).
    from collections import Counter

    import fgo.smoother
    from fgo.config import FgoConfig, SmootherConfig
    from fgo.run import run_fgo
    from gate.base import make_gate
    from gnss_io.sim.scenario import SimConfig, simulate

    log = simulate(SimConfig(preset="urban", duration_s=20.0, seed=3, rate_hz=10.0)).log
    emits: Counter = Counter()
    real = fgo.smoother.add_pseudorange_factors

    def counting(graph, pose_key, *args, **kwargs):
        emits[pose_key] += 1
        return real(graph, pose_key, *args, **kwargs)

    monkeypatch.setattr(fgo.smoother, "add_pseudorange_factors", counting)
    result = run_fgo(log, make_gate("passthrough"), FgoConfig(smoother=SmootherConfig(key_interval_s=0.5)))
    assert result.key_states < int(np.sum(result.status == "fgo"))  # epochs were carried
    carried_keys = [k for k, n in emits.items() if n > 1]
    # the last key state may be cut by the end of the log; every other one is emitted once
    assert len(carried_keys) <= 1, f"{len(carried_keys)} key states got their rows in two parts"


def test_signal_groups_without_the_sort_are_the_sorted_ones():
    # The shortcut for epochs naming the same signals in the same order gives the groups the
    # sort gives; a satellite lost, gained, reordered or named twice in an epoch takes the sort.
    from fgo.carry import _groups, _groups_of

    base = np.array(["G01", "E11", "R07", "C20", "G05"])
    cases = {
        "same": [base, base.copy(), base.copy()],
        "lost": [base, base[:-1], base.copy()],
        "gained": [base, np.append(base, "J02"), base.copy()],
        "reordered": [base, base[::-1].copy(), base.copy()],
        "twice": [np.append(base, "G01"), np.append(base, "G01")],
    }
    for name, keys in cases.items():
        got, want = _groups_of(keys), _groups(np.concatenate(keys))
        np.testing.assert_array_equal(got[0], want[0], err_msg=name)
        np.testing.assert_array_equal(got[1], want[1], err_msg=name)
        assert got[2] == want[2], name
