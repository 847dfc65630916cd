"""Factor construction: navigation frame, GNSS factors, clock model, IMU and motion models.

Everything here is a native GTSAM factor (C++ evaluation); Python only constructs them.
GTSAM has no vectorised constructor, so building an epoch's factors is one constructor call
per observation; all arithmetic feeding them (sigmas, wavelengths, time intervals) is done
on whole arrays beforehand.

Frames: the navigation frame is ENU at an origin (the first single-point fix,
:class:`gnss_io.frames.EnuFrame`); poses are ``T_nav_body`` with body = IMU, forward-left-up;
``ecef_T_nav`` (:func:`ecef_T_nav_pose`) maps navigation to ECEF.
Units: GTSAM's GNSS factors take receiver clock biases in **seconds** and Doppler in Hz
(range rate = −λ·D); clock states are therefore in seconds and drift in s/s.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from fgo.keys import ZERO_BIAS_KEY, ZERO_CLOCK_KEY, EpochKeys
from fgo.noise import ClockNoise, ImuNoise, MotionNoise, ObservationNoise, observation_models
from gnss_io.frames import EnuFrame
from gnss_io.interpolation import interp_rows
from gnss_io.types import OdometrySamples

__all__ = [
    "ecef_T_nav_pose",
    "add_pseudorange_factors",
    "add_doppler_factors",
    "zero_clock_prior",
    "clock_dynamics_factors",
    "imu_params",
    "preintegrate_imu",
    "ImuGrid",
    "sorted_unique",
    "cv_params",
    "constant_velocity_factor",
    "level_factor",
    "odometry_increment",
    "odometry_factor",
    "level_attitude_rad",
    "normal_gravity_mps2",
]

logger = logging.getLogger(__name__)

_UP = gtsam.Unit3(np.array([0.0, 0.0, 1.0]))


def ecef_T_nav_pose(frame: EnuFrame) -> gtsam.Pose3:
    """The navigation frame as the GTSAM pose ``ecef_T_nav`` (what the GNSS factors take)."""
    return gtsam.Pose3(gtsam.Rot3(frame.R_ecef_nav), frame.origin_ecef_m)


# --------------------------------------------------------------------------- GNSS factors

def add_pseudorange_factors(graph: gtsam.NonlinearFactorGraph, pose_key: int, clock_keys: list[int],
                            pr_corrected_m: NDArray, sat_p_ecef_m: NDArray, sigma_m: NDArray,
                            lever_body_m: NDArray, ecef_T_nav: gtsam.Pose3, noise: ObservationNoise) -> None:
    """One ``PseudorangeFactorArm`` per row.

    ``pr_corrected_m`` (n,) already holds + c·dt_sat − iono − tropo, so the factors get a
    satellite clock of 0; ``clock_keys`` (n,) names each row's receiver clock (seconds).
    ``lever_body_m``: (3,), or (n, 3) for a lever per row.
    ``ecef_T_nav``: the navigation frame (:func:`ecef_T_nav_pose`).
    """
    T = ecef_T_nav
    lever = np.asarray(lever_body_m, dtype=np.float64)
    models = observation_models(sigma_m, noise)
    levers = lever if lever.ndim == 2 else itertools.repeat(lever)  # per row: rows carried onto a key state
    for key, rho, sat, lv, model in zip(clock_keys, pr_corrected_m.tolist(), sat_p_ecef_m, levers, models):
        graph.add(gtsam.PseudorangeFactorArm(pose_key, key, rho, sat, lv, T, 0.0, model))


def add_doppler_factors(graph: gtsam.NonlinearFactorGraph, keys: EpochKeys, doppler_hz: NDArray,
                        wavelength_m: NDArray, sat_p_ecef_m: NDArray, sat_v_ecef_mps: NDArray,
                        sat_clk_drift_sps: NDArray, rx_nominal_ecef_m: NDArray, lever_body_m: NDArray,
                        omega_body_radps: NDArray, sigma_mps: NDArray, ecef_T_nav: gtsam.Pose3,
                        noise: ObservationNoise) -> None:
    """One ``DopplerFactorArm`` per row (range-rate error in m/s, sigma ``sigma_mps``).

    GTSAM's factor has no drift state: it takes the drift as (b_curr − b_prev)/Δt of two clock
    keys. We give it the constant zero clock ``w0`` (held at 0, see :func:`zero_clock_prior`)
    as b_prev, the epoch's drift state d_k (s/s) as b_curr and Δt = 1 s, so it reads d_k itself:
    the instantaneous, constellation-common receiver drift at the epoch. (Two consecutive
    bias states instead would be tied with weights (c/(Δt·σ))² ≈ 4e21 s⁻² at 10 Hz; chains of
    such differences lose the absolute clock to rounding, and GTSAM reported indeterminate
    systems.) The line of sight is taken from ``rx_nominal_ecef_m`` (the predicted antenna
    position; (3,), or (n, 3) with ``omega_body_radps`` (n, 3) for rows of several epochs).
    ``ecef_T_nav``: the navigation frame (:func:`ecef_T_nav_pose`).
    """
    T = ecef_T_nav
    lever = np.asarray(lever_body_m, dtype=np.float64)
    rx = np.asarray(rx_nominal_ecef_m, dtype=np.float64)
    omega = np.asarray(omega_body_radps, dtype=np.float64)
    pose, vel, drift, zero = keys.pose, keys.velocity, keys.drift, ZERO_CLOCK_KEY
    models = observation_models(sigma_mps, noise)
    # a nominal antenna and body rate per row: rows of several epochs carried onto a key state
    rxs = rx if rx.ndim == 2 else itertools.repeat(rx)
    omegas = omega if omega.ndim == 2 else itertools.repeat(omega)
    for d, lam, sp, sv, sd, rxi, om, model in zip(doppler_hz.tolist(), wavelength_m.tolist(), sat_p_ecef_m,
                                                  sat_v_ecef_mps, sat_clk_drift_sps.tolist(), rxs, omegas, models):
        graph.add(gtsam.DopplerFactorArm(pose, vel, zero, drift, d, lam, sp, sv, rxi, lever, T, om, 1.0, sd, model))


_ZERO_CLOCK_MODEL = gtsam.noiseModel.Isotropic.Sigma(1, 1e-12)


def zero_clock_prior() -> gtsam.PriorFactorDouble:
    """Holds the zero clock ``w0`` at 0 (1 ps: exact for every purpose here)."""
    return gtsam.PriorFactorDouble(ZERO_CLOCK_KEY, 0.0, _ZERO_CLOCK_MODEL)


# --------------------------------------------------------------------------- receiver clock

_ONE_1x1, _MINUS_ONE_1x1 = np.array([[1.0]]), np.array([[-1.0]])
_CLOCK_MODELS: dict[tuple[float, float, float], tuple] = {}


def _clock_models(q_drift: float, q_bias: float, dt_s: float) -> tuple:
    """Noise models (drift, bias) and the −Δt block of the clock factors for one interval,
    cached: the epoch interval repeats (models are immutable), so an epoch builds none."""
    key = (q_drift, q_bias, dt_s)
    out = _CLOCK_MODELS.get(key)
    if out is None:
        sigma_d = float(np.sqrt(q_drift * dt_s))
        sigma_b = float(np.sqrt(q_bias * dt_s))
        # Isotropic, not Diagonal.Sigmas: GTSAM's "smart" Diagonal.Sigmas makes any sigma
        # below 1e-8 a Constrained model (sigma_b is 1e-9 s at 10 Hz), and every clique holding
        # one (and the marginals made from it) is then eliminated by Constrained::QR, a
        # column-by-column Gram-Schmidt (measured 8 % of a 10 Hz run). Same weights, same
        # trajectories to the last digit, faster.
        out = (gtsam.noiseModel.Isotropic.Sigma(1, sigma_d), gtsam.noiseModel.Isotropic.Sigma(1, sigma_b),
               np.array([[-dt_s]]))
        if len(_CLOCK_MODELS) > 10_000:  # irregular intervals: bounded
            _CLOCK_MODELS.clear()
        _CLOCK_MODELS[key] = out
    return out


def clock_dynamics_factors(prev: EpochKeys, cur: EpochKeys, systems: tuple[str, ...], dt_s: float,
                           clock: ClockNoise, linearization: gtsam.Values, *,
                           bias_continuity: bool = True) -> list[gtsam.NonlinearFactor]:
    """Clock model between two epochs: b_s,k − b_s,k−1 − d_{k−1}·Δt = w_b per constellation s,
    and d_k − d_{k−1} = w_d.

    The bias rows are linear in the states, so they are exact Gaussian factors
    (``JacobianFactor`` in a ``LinearContainerFactor``): native, three keys each, expressed
    at ``linearization`` (any point holding the three states: the factor is linear, so the
    choice does not change it). Inter-system biases follow as the difference of two such
    walks. With ``bias_continuity`` false (a receiver clock jump) only the drift row is added.
    """
    factors: list[gtsam.NonlinearFactor] = []
    drift_model, bias_model, minus_dt = _clock_models(clock.q_drift_s2_per_s3, clock.q_bias_s2_per_s, dt_s)
    factors.append(gtsam.BetweenFactorDouble(prev.drift, cur.drift, 0.0, drift_model))
    if not bias_continuity:
        return factors
    model, one, minus_one = bias_model, _ONE_1x1, _MINUS_ONE_1x1
    d0 = linearization.atDouble(prev.drift)
    for s in systems:
        kc, kp = cur.clock(s), prev.clock(s)
        # Residual at the linearisation point r0; the factor is A·δ = −r0 (exact: linear).
        r0 = linearization.atDouble(kc) - linearization.atDouble(kp) - dt_s * d0
        jf = gtsam.JacobianFactor(kc, one, kp, minus_one, prev.drift, minus_dt, np.array([-r0]), model)
        factors.append(gtsam.LinearContainerFactor(jf, linearization))
    return factors


# --------------------------------------------------------------------------- IMU

def normal_gravity_mps2(lat_rad: float, h_m: float) -> float:
    """WGS 84 normal gravity (Somigliana, with the free-air height term), m/s²."""
    s2 = np.sin(lat_rad) ** 2
    g0 = 9.7803253359 * (1 + 0.00193185265241 * s2) / np.sqrt(1 - 0.00669437999013 * s2)
    return float(g0 - 3.086e-6 * h_m)


def imu_params(noise: ImuNoise, gravity_mps2: float) -> gtsam.PreintegrationCombinedParams:
    """Combined preintegration parameters for an ENU (z up) navigation frame."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(gravity_mps2)
    p.setAccelerometerCovariance(np.eye(3) * noise.accel_noise_mps2_rthz ** 2)
    p.setGyroscopeCovariance(np.eye(3) * noise.gyro_noise_radps_rthz ** 2)
    p.setIntegrationCovariance(np.eye(3) * noise.integration_sigma_m ** 2)
    p.setBiasAccCovariance(np.eye(3) * noise.accel_bias_rw_mps3_rthz ** 2)
    p.setBiasOmegaCovariance(np.eye(3) * noise.gyro_bias_rw_radps2_rthz ** 2)
    return p


def preintegrate_imu(pim: gtsam.PreintegratedCombinedMeasurements, t_imu_s: NDArray, fw_imu: NDArray, t0_s: float,
                     t1_s: float) -> gtsam.PreintegratedCombinedMeasurements:
    """Integrate the IMU between two times into ``pim`` (reset by the caller), and return it.

    ``t_imu_s`` (N,) sample times and ``fw_imu`` (N, 6) specific force (m/s², body) and angular
    rate (rad/s, body) side by side. The interval is cut at every sample time; each piece uses
    the measurement linearly interpolated at its midpoint (exact for measurements linear in
    time). Gaps are bridged by the interpolation.
    """
    a, b = np.searchsorted(t_imu_s, [t0_s, t1_s], side="right")
    cuts = np.concatenate([[t0_s], t_imu_s[a:b], [t1_s]])
    cuts = cuts[np.concatenate([[True], np.diff(cuts) > 1e-9])]
    if cuts[-1] < t1_s - 1e-9:
        cuts = np.append(cuts, t1_s)
    if cuts.size < 2:
        return pim
    mid = 0.5 * (cuts[1:] + cuts[:-1])
    dt = np.diff(cuts).tolist()
    m = interp_rows(t_imu_s, fw_imu, mid)
    for row, dti in zip(m, dt):
        pim.integrateMeasurement(row[:3], row[3:], dti)
    return pim


def sorted_unique(x: NDArray) -> NDArray:
    """np.unique of a float array without NaN (the same sorted values). np.unique's first call on
    floats imports numpy.ma (~10 ms of a run's own time) to look for NaNs."""
    s = np.sort(x)
    if s.size and np.isnan(s[-1]):
        return np.unique(s)
    return s[np.concatenate([[True], s[1:] != s[:-1]])] if s.size else s


@dataclass(frozen=True)
class ImuGrid:
    """IMU measurements prepared once for a whole run: the time axis cut at every IMU sample
    and every GNSS epoch, with the measurement interpolated at each piece's midpoint.

    ``cuts_s`` (P + 1,), ``fw_mid`` (P, 6) specific force and rate, ``dt_s`` (P,). Integrating
    from one epoch to the next is then a slice (what :func:`preintegrate_imu` computes, without
    its per-call searching and interpolation).
    """

    cuts_s: NDArray[np.float64]
    fw_mid: NDArray[np.float64]
    dt_s: NDArray[np.float64]
    t_imu_s: NDArray[np.float64]
    fw_imu: NDArray[np.float64]
    t_epochs_s: NDArray[np.float64]
    fw_epochs: NDArray[np.float64]
    # The pieces as Python lists of contiguous (3,) rows and floats, made once: integrating
    # then creates no numpy object per IMU sample (before: two slices and a row per sample).
    _acc_rows: list = field(default_factory=list, repr=False, compare=False)
    _gyr_rows: list = field(default_factory=list, repr=False, compare=False)
    _dt_list: list = field(default_factory=list, repr=False, compare=False)
    # epoch time -> (its index in cuts_s, its index in t_epochs_s): the times integrate() and
    # at() are asked for are epoch times, found without a search
    _epoch_index: dict = field(default_factory=dict, repr=False, compare=False)

    @staticmethod
    def build(t_imu_s: NDArray, fw_imu: NDArray, t_epochs_s: NDArray) -> "ImuGrid":
        cuts = sorted_unique(np.concatenate([np.ravel(t_imu_s), np.ravel(t_epochs_s)]))
        mid = 0.5 * (cuts[1:] + cuts[:-1])
        t_ep = np.asarray(t_epochs_s, dtype=np.float64)
        fw_mid = interp_rows(t_imu_s, fw_imu, mid)
        dt = np.diff(cuts)
        index = dict(zip(t_ep.tolist(), zip(np.searchsorted(cuts, t_ep).tolist(), range(t_ep.shape[0]))))
        return ImuGrid(cuts, fw_mid, dt, t_imu_s, fw_imu, t_ep, interp_rows(t_imu_s, fw_imu, t_ep),
                       list(np.ascontiguousarray(fw_mid[:, :3])), list(np.ascontiguousarray(fw_mid[:, 3:])),
                       dt.tolist(), index)

    def _cut(self, t_s: float) -> int | None:
        """Index of ``t_s`` in ``cuts_s``, None if it is not a cut point."""
        hit = self._epoch_index.get(t_s)
        if hit is not None:
            return hit[0]
        i = int(np.searchsorted(self.cuts_s, t_s))
        return i if i < self.cuts_s.shape[0] and self.cuts_s[i] == t_s else None

    def integrate(self, pim: gtsam.PreintegratedCombinedMeasurements, t0_s: float, t1_s: float) -> bool:
        """Integrate [t0, t1] into ``pim`` if both are cut points; False (nothing done) otherwise."""
        i0, i1 = self._cut(t0_s), self._cut(t1_s)
        if i0 is None or i1 is None:
            return False
        if self._dt_list:
            integrate = pim.integrateMeasurement
            for acc, gyr, dt in zip(self._acc_rows[i0:i1], self._gyr_rows[i0:i1], self._dt_list[i0:i1]):
                integrate(acc, gyr, dt)
            return True
        for row, dt in zip(self.fw_mid[i0:i1], self.dt_s[i0:i1].tolist()):
            pim.integrateMeasurement(row[:3], row[3:], dt)
        return True

    def at(self, t_s: float) -> NDArray[np.float64]:
        """Measurement (6,) linearly interpolated at ``t_s`` (precomputed at the epoch times)."""
        hit = self._epoch_index.get(t_s)
        if hit is not None:
            return self.fw_epochs[hit[1]]
        i = int(np.searchsorted(self.t_epochs_s, t_s))
        if i < self.t_epochs_s.shape[0] and self.t_epochs_s[i] == t_s:
            return self.fw_epochs[i]
        return interp_rows(self.t_imu_s, self.fw_imu, np.array([t_s]))[0]


def level_attitude_rad(f_body_mps2: NDArray) -> tuple[float, float]:
    """Roll and pitch (rad) of a body at rest from its mean specific force ``(3,)`` (FLU)."""
    fx, fy, fz = (float(v) for v in f_body_mps2)
    return float(np.arctan2(fy, fz)), float(np.arctan2(-fx, np.hypot(fy, fz)))


# --------------------------------------------------------------------------- without an IMU

def cv_params(motion: MotionNoise) -> gtsam.PreintegrationParams:
    """Preintegration parameters of the constant-velocity model: a 'virtual IMU' that reads
    zero specific force and rate in a gravity-free frame, so ``ImuFactor`` encodes
    p_j = p_i + v_i·Δt, v_j = v_i, R_j = R_i with white acceleration and rate noise."""
    p = gtsam.PreintegrationParams.MakeSharedU(0.0)
    p.setAccelerometerCovariance(np.diag([motion.cv_accel_h_mps2_rthz ** 2, motion.cv_accel_h_mps2_rthz ** 2,
                                          motion.cv_accel_v_mps2_rthz ** 2]))
    p.setGyroscopeCovariance(np.eye(3) * motion.cv_gyro_radps_rthz ** 2)
    p.setIntegrationCovariance(np.eye(3) * 1e-8)
    return p


_ZERO3 = np.zeros(3)
_CV_STEPS = 4  # covariance of position from white acceleration needs a few steps to get the dt³/3 shape


def constant_velocity_factor(prev: EpochKeys, cur: EpochKeys, dt_s: float,
                             params: gtsam.PreintegrationParams) -> gtsam.ImuFactor:
    """Constant-velocity motion factor between two epochs (see :func:`cv_params`)."""
    pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
    step = dt_s / _CV_STEPS
    for _ in range(_CV_STEPS):
        pim.integrateMeasurement(_ZERO3, _ZERO3, step)
    return gtsam.ImuFactor(prev.pose, prev.velocity, cur.pose, cur.velocity, ZERO_BIAS_KEY, pim)


def level_factor(keys: EpochKeys, sigma_rad: float) -> gtsam.AttitudeFactorPose3:
    """Keep the body z axis near the navigation up axis (a car without IMU is level)."""
    return gtsam.AttitudeFactorPose3(keys.pose, _UP, gtsam.noiseModel.Isotropic.Sigma(2, sigma_rad), _UP)


def odometry_increment(odo: OdometrySamples, t0_s: float, t1_s: float) -> tuple[float, NDArray[np.float64], float]:
    """Planar motion between two times from wheel speed and yaw rate (unicycle model).

    Returns ``(dyaw_rad, dp_body0_m (3,), mean_speed_mps)``: heading change and translation
    expressed in the body frame at ``t0_s``. Speed and yaw rate are linearly interpolated;
    the interval is integrated in ~20 ms steps (midpoint rule).
    """
    dt = t1_s - t0_s
    n = max(int(np.ceil(dt / 0.02)), 1)
    edges = np.linspace(t0_s, t1_s, n + 1)
    mid = 0.5 * (edges[1:] + edges[:-1])
    h = dt / n
    v = np.interp(mid, odo.t_gps_s, odo.speed_mps)
    w = np.interp(mid, odo.t_gps_s, odo.yaw_rate_radps)
    yaw_edges = np.concatenate([[0.0], np.cumsum(w * h)])
    yaw_mid = 0.5 * (yaw_edges[1:] + yaw_edges[:-1])
    dx = float(np.sum(v * np.cos(yaw_mid)) * h)
    dy = float(np.sum(v * np.sin(yaw_mid)) * h)
    return float(yaw_edges[-1]), np.array([dx, dy, 0.0]), float(np.mean(np.abs(v)))


def odometry_factor(prev: EpochKeys, cur: EpochKeys, odo: OdometrySamples, t0_s: float, t1_s: float,
                    motion: MotionNoise, *, increment: tuple[float, NDArray, float] | None = None
                    ) -> gtsam.BetweenFactorPose3:
    """Relative-pose factor from wheel odometry between two epochs (body frame FLU).

    ``increment`` is :func:`odometry_increment`'s result when the caller has it already.
    """
    dyaw, dp, speed = increment if increment is not None else odometry_increment(odo, t0_s, t1_s)
    dt = t1_s - t0_s
    s_along = (motion.odo_speed_sigma_mps + motion.odo_scale_sigma * speed) * dt
    sigmas = np.array([motion.odo_tilt_sigma_radps * dt, motion.odo_tilt_sigma_radps * dt,
                       motion.odo_yaw_rate_sigma_radps * dt,
                       s_along, motion.odo_lateral_sigma_mps * dt, motion.odo_vertical_sigma_mps * dt])
    delta = gtsam.Pose3(gtsam.Rot3.Yaw(dyaw), dp)
    return gtsam.BetweenFactorPose3(prev.pose, cur.pose, delta, gtsam.noiseModel.Diagonal.Sigmas(sigmas))
