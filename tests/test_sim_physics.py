"""Physics of the simulator, checked from the written log with the receiver-side code.

Each test reads a simulated log back (:func:`gnss_io.log.read_log`), recomputes satellites
with :mod:`gnss_io.orbits` from the log's own ephemerides and compares with what the
simulator says it did. Ray/wall geometry is re-done here by brute force over every wall, so
the simulator's grid broad phase is not trusted.
"""

from __future__ import annotations

import json
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from fgo.factors import ecef_T_nav_pose
from gnss_io.corrections import elevation_azimuth_rad, klobuchar_delay_m, saastamoinen_delay_m
from gnss_io.frames import EnuFrame
from gnss_io.log import read_log, write_log
from gnss_io.orbits import EphemerisTable, transmit_states
from gnss_io.sim.imu import ImuErrorParams
from gnss_io.sim.presets import get_preset
from gnss_io.sim.scenario import SimConfig, simulate
from gnss_io.types import SPEED_OF_LIGHT_MPS
import pymap3d


def _brute_force_blocked(city, o_enu, d_enu, t_max_h=None, exclude=None):
    """(M,) any wall crossed below its top by rays o + t·d (t > 0), against all walls."""
    out = np.zeros(len(o_enu), dtype=bool)
    a, b, h = city.wall_a_xy_m, city.wall_b_xy_m, city.wall_height_m
    e = b - a
    for i in range(len(o_enu)):  # per ray, vectorised over all walls: independent of the grid
        dh = np.hypot(d_enu[i, 0], d_enu[i, 1])
        u = d_enu[i, :2] / dh
        tan_el = d_enu[i, 2] / dh
        ao = a - o_enu[i, :2]
        den = u[0] * e[:, 1] - u[1] * e[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ao[:, 0] * e[:, 1] - ao[:, 1] * e[:, 0]) / den
            s = (ao[:, 0] * u[1] - ao[:, 1] * u[0]) / den
        hit = (np.abs(den) > 1e-12) & (t > 1e-6) & (s >= 0) & (s <= 1) & (o_enu[i, 2] + t * tan_el < h)
        if t_max_h is not None:
            hit &= t <= t_max_h[i]
        if exclude is not None:
            hit[exclude[i]] = False
        out[i] = hit.any()
    return out


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """deep_urban, 20 s at 1 Hz, written and read back."""
    res = simulate(SimConfig(preset="deep_urban", duration_s=20.0, seed=11, rate_hz=1.0))
    path = tmp_path_factory.mktemp("sim") / "deep.mcap"
    write_log(path, res.log)
    return res, read_log(path)


@pytest.fixture(scope="module")
def ideal(tmp_path_factory):
    """urban, 30 s at 10 Hz, with an ideal receiver (no noise, multipath or atmosphere error)
    and an ideal IMU, written and read back."""
    sp = replace(get_preset("urban").signal, noise=False, multipath=False, atmosphere_errors=False)
    res = simulate(SimConfig(preset="urban", duration_s=30.0, seed=5, signal=sp, imu_errors=ImuErrorParams.ideal()))
    path = tmp_path_factory.mktemp("sim") / "ideal.mcap"
    write_log(path, res.log)
    return res, read_log(path)


def _receiver_side(log):
    """Satellites at transmit time and the antenna at the epoch tag, from the log alone."""
    obs = log.obs
    table = EphemerisTable.from_records(list(log.ephemerides))
    st = transmit_states(table, obs.sat_id, obs.t_gps_s, obs.pr_m)
    ep = obs.epoch_index
    lever = np.array(log.info.mounting.lever_body_m)
    q = log.truth.q_enu_body_wxyz[ep]
    psi = 2.0 * np.arctan2(q[:, 3], q[:, 0])  # the simulated car only yaws
    lever_enu = np.column_stack([np.cos(psi) * lever[0] - np.sin(psi) * lever[1],
                                 np.sin(psi) * lever[0] + np.cos(psi) * lever[1], np.full(len(ep), lever[2])])
    frame = EnuFrame.from_lla(tuple(json.loads(log.info.extra["origin_lla"])))
    rx_ecef = log.truth.p_ecef_m[ep] + frame.vec_to_ecef(lever_enu)
    return st, rx_ecef, frame


def test_los_labelled_rays_do_not_hit_buildings(noisy):
    res, log = noisy
    st, rx_ecef, frame = _receiver_side(log)
    los = log.labels.nlos == 0
    assert los.sum() > 100
    rx = frame.to_nav(rx_ecef[los])
    d = frame.to_nav(st.p_ecef_m[los]) - rx
    assert not _brute_force_blocked(res.city, rx, d).any()


def test_nlos_labelled_rays_are_blocked(noisy):
    res, log = noisy
    st, rx_ecef, frame = _receiver_side(log)
    nlos = log.labels.nlos == 1
    assert nlos.sum() > 50
    rx = frame.to_nav(rx_ecef[nlos])
    d = frame.to_nav(st.p_ecef_m[nlos]) - rx
    assert _brute_force_blocked(res.city, rx, d).all()


def test_nlos_extra_delay_is_the_reflection_geometry(ideal):
    res, log = ideal
    det = res.details
    nlos = np.flatnonzero(det.nlos)
    assert len(nlos) > 100
    R, S, Q = det.rx_enu_m[nlos], det.sat_enu_m[nlos], det.q_enu_m[nlos]
    w = det.reflect_wall[nlos]
    c = res.city
    # Q lies on its facade (inside the segment, below the roof) ...
    a, e = c.wall_a_xy_m[w], c.wall_b_xy_m[w] - c.wall_a_xy_m[w]
    s = np.einsum("ij,ij->i", Q[:, :2] - a, e) / np.einsum("ij,ij->i", e, e)
    assert np.all((s >= 0) & (s <= 1) & (Q[:, 2] > 0) & (Q[:, 2] < c.wall_height_m[w]))
    assert np.abs(np.einsum("ij,ij->i", Q[:, :2] - a, c.wall_normal_xy[w])).max() < 1e-6
    # ... mirror reflections are specular: the outgoing ray is the incoming one mirrored at the
    # facade; scattered paths start at the facade point nearest to the (off-wall) specular point
    spec = det.specular[nlos]
    assert spec.mean() > 0.3 and (~spec).any()
    n3 = np.column_stack([c.wall_normal_xy[w], np.zeros(len(w))])
    incoming = (Q - S) / np.linalg.norm(Q - S, axis=1)[:, None]
    to_rx = (R - Q) / np.linalg.norm(R - Q, axis=1)[:, None]
    mirrored = incoming - 2.0 * np.einsum("ij,ij->i", incoming, n3)[:, None] * n3
    np.testing.assert_allclose(to_rx[spec], mirrored[spec], atol=1e-9)
    assert np.all(np.linalg.norm(to_rx[~spec] - mirrored[~spec], axis=1) > 1e-6)
    # ... its legs are free (brute force, the reflecting wall itself excluded) ...
    assert not _brute_force_blocked(c, R, Q - R, t_max_h=np.hypot(*(Q - R)[:, :2].T) - 1e-3, exclude=w).any()
    assert not _brute_force_blocked(c, Q, S - Q, exclude=w).any()
    # ... and the extra path is positive and is exactly the pseudorange error (ideal receiver)
    geom = np.linalg.norm(S - Q, axis=1) + np.linalg.norm(Q - R, axis=1) - np.linalg.norm(S - R, axis=1)
    assert geom.min() > 0
    np.testing.assert_allclose(det.extra_delay_m[nlos], geom, atol=1e-6)
    lab = log.labels
    np.testing.assert_allclose(lab.pr_error_m[nlos], geom, atol=1e-5)  # 2e7 m pseudoranges: float64 ~4e-9 m


def test_elevation_azimuth_agree_with_receiver_side(noisy):
    res, log = noisy
    st, rx_ecef, _ = _receiver_side(log)
    el, az = elevation_azimuth_rad(rx_ecef_m=rx_ecef, sat_ecef_m=st.p_ecef_m)
    assert st.valid.all()
    assert np.degrees(np.abs(el - res.details.el_rad)).max() < 0.01
    daz = np.angle(np.exp(1j * (az - res.details.az_rad)))
    assert np.degrees(np.abs(daz)).max() < 0.01


def test_noise_free_imu_reproduces_truth_over_10s(ideal):
    """GTSAM preintegration of the logged ideal IMU from the truth state at t_a predicts the
    truth at t_a + 10 s. The simulator defines its truth as the exact integral of the
    piecewise-constant IMU samples in GTSAM's discretisation, so only rounding and the
    ECEF↔ENU conversion (~1e-9 m) remain; 1 mm / 0.1 mm/s / 1 µrad still catch a wrong
    gravity sign (490 m), a body-frame mix-up, or a one-sample time shift (~0.1 m)."""
    res, log = ideal
    frame = EnuFrame.from_lla(tuple(json.loads(log.info.extra["origin_lla"])))
    tr = log.truth
    imu = log.imu
    yaw_rate = np.abs(imu.w_body_radps[:, 2])
    i_a = int(np.searchsorted(tr.t_gps_s, tr.t_gps_s[0] + 12.0))
    i_b = int(np.searchsorted(tr.t_gps_s, tr.t_gps_s[i_a] + 10.0))
    k_a = int(np.searchsorted(imu.t_gps_s, tr.t_gps_s[i_a] - 1e-6))
    k_b = int(np.searchsorted(imu.t_gps_s, tr.t_gps_s[i_b] - 1e-6))
    assert k_b - k_a == 1000
    speed = np.linalg.norm(tr.v_ecef_mps[i_a:i_b], axis=1)
    assert speed.max() > 3.0  # the window is not a standstill

    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(np.eye(3) * 1e-6)
    params.setGyroscopeCovariance(np.eye(3) * 1e-8)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    pim = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    for k in range(k_a, k_b):
        pim.integrateMeasurement(imu.f_body_mps2[k], imu.w_body_radps[k], imu.t_gps_s[k + 1] - imu.t_gps_s[k])

    def nav_state(i):
        q = tr.q_enu_body_wxyz[i]
        return gtsam.NavState(gtsam.Rot3.Quaternion(*q), frame.to_nav(tr.p_ecef_m[i][None])[0],
                              tr.v_ecef_mps[i] @ frame.R_ecef_nav)

    pred = pim.predict(nav_state(i_a), gtsam.imuBias.ConstantBias())
    truth_b = nav_state(i_b)
    assert np.linalg.norm(pred.position() - truth_b.position()) < 1e-3
    assert np.linalg.norm(pred.velocity() - truth_b.velocity()) < 1e-4
    assert np.linalg.norm(gtsam.Rot3.Logmap(pred.attitude().between(truth_b.attitude()))) < 1e-6
    assert yaw_rate[k_a:k_b].max() > 0 or speed.std() > 0


def test_gtsam_pseudorange_factor_is_zero_at_truth(ideal):
    """Noise-free line-of-sight pseudoranges, corrected with the receiver-side atmosphere
    models, give |error| < 1 mm at the true pose and clock: what remains is the vehicle's
    motion between the receive-time tag and the true reception time (|v|·|dt_rx| ≲ 0.3 mm)."""
    res, log = ideal
    st, _, frame = _receiver_side(log)
    obs, lab = log.obs, log.labels
    ep = obs.epoch_index
    ecef_T_nav = ecef_T_nav_pose(frame)
    lever = np.array(log.info.mounting.lever_body_m)
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    lat, lon, h = pymap3d.ecef2geodetic(*res.details.rx_ecef_m.T, deg=False)
    el, az = res.details.el_rad, res.details.az_rad
    corr = klobuchar_delay_m(log.iono, lat, lon, el, az, obs.t_gps_s, obs.freq_hz) + saastamoinen_delay_m(lat, h, el)
    rows = np.flatnonzero(lab.nlos == 0)[::7]
    assert len(rows) > 200
    errors = []
    for i in rows:
        k = ep[i]
        q = log.truth.q_enu_body_wxyz[k]
        pose = gtsam.Pose3(gtsam.Rot3.Quaternion(*q), frame.to_nav(log.truth.p_ecef_m[k][None])[0])
        f = gtsam.PseudorangeFactorArm(1, 2, float(obs.pr_m[i] - corr[i]), st.p_ecef_m[i], lever, ecef_T_nav,
                                       float(st.clk_s[i]), noise)
        v = gtsam.Values()
        v.insert(1, pose)
        v.insert(2, float(res.details.clock_bias_s[k]))
        errors.append(f.unwhitenedError(v)[0])
    assert np.max(np.abs(errors)) < 1e-3


def test_gtsam_doppler_factor_is_zero_at_truth(ideal):
    """Noise-free LOS Doppler at the true velocity, angular rate and clock drift: the
    simulator uses DopplerFactorArm's own range-rate form (with the Sagnac-rate sign of the
    GTSAM wheel, which differs from RTKLIB's by ~1e-2 m/s), so the error is round-off plus
    the acceleration over |dt_rx| (< 1e-4 m/s)."""
    res, log = ideal
    st, rx_ecef, frame = _receiver_side(log)
    obs, lab, tr = log.obs, log.labels, log.truth
    ep = obs.epoch_index
    ecef_T_nav = ecef_T_nav_pose(frame)
    lever = np.array(log.info.mounting.lever_body_m)
    dt = 0.1
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    rows = np.flatnonzero(lab.nlos == 0)[::7]
    imu_k = np.searchsorted(log.imu.t_gps_s, tr.t_gps_s - 1e-6)
    errors = []
    for i in rows:
        k = ep[i]
        lam = SPEED_OF_LIGHT_MPS / obs.freq_hz[i]
        q = tr.q_enu_body_wxyz[k]
        pose = gtsam.Pose3(gtsam.Rot3.Quaternion(*q), frame.to_nav(tr.p_ecef_m[k][None])[0])
        omega = log.imu.w_body_radps[imu_k[k]]
        f = gtsam.DopplerFactorArm(1, 2, 3, 4, float(obs.doppler_hz[i]), float(lam), st.p_ecef_m[i],
                                   st.v_ecef_mps[i], rx_ecef[i], lever, ecef_T_nav, omega, dt,
                                   float(st.clk_drift_sps[i]), noise)
        b = float(res.details.clock_bias_s[k])
        v = gtsam.Values()
        v.insert(1, pose)
        v.insert(2, tr.v_ecef_mps[k] @ frame.R_ecef_nav)
        v.insert(3, b - float(res.details.clock_drift_sps[k]) * dt)
        v.insert(4, b)
        errors.append(f.unwhitenedError(v)[0])
    assert len(errors) > 200
    assert np.max(np.abs(errors)) < 1e-4
