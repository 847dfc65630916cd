"""Noise models of the smoother: observation noise settings, GTSAM noise models and robust
kernels, IMU, clock and motion noise.

The observation sigmas themselves follow one rule, :class:`gnss_io.obs_model.SigmaRule` (the
receiver's own std with a floor where it reports one, else the single-point solver's elevation /
C/N0 model); the epoch stream applies it with the settings of :class:`ObservationNoise`
(:attr:`ObservationNoise.pr_rule`, :attr:`ObservationNoise.doppler_rule`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import gtsam
import numpy as np
from numpy.typing import NDArray

from gnss_io.obs_model import SigmaRule

__all__ = [
    "RobustKernel",
    "Weighting",
    "ObservationNoise",
    "ImuNoise",
    "ClockNoise",
    "MotionNoise",
    "observation_model",
    "observation_models",
]


class RobustKernel(Enum):
    """M-estimator applied to the GNSS factors (``--robust``)."""

    NONE = "none"
    HUBER = "huber"
    CAUCHY = "cauchy"


class Weighting(Enum):
    """Where pseudorange sigmas come from (``--weighting``)."""

    MODEL = "model"          # elevation and C/N0 model
    PREDICTED = "predicted"  # the gate's predicted error sigma_m where it gives one, else the model


#: Default kernel widths in whitened units. Huber: 1.345, the classical 95 % efficiency under
#: Gaussian noise. Cauchy: 1.0 rather than its 95 %-efficiency 2.385: NLOS errors are many
#: sigmas and skewed, and on both the simulated deep_urban drive and the Berlin drive k = 1
#: halves the error of k = 2.385 (docs/fgo.md has the numbers).
_DEFAULT_K = {RobustKernel.HUBER: 1.345, RobustKernel.CAUCHY: 1.0}


@dataclass(frozen=True)
class ObservationNoise:
    """GNSS observation noise.

    pr_sigma_zenith_m : pseudorange sigma at zenith and at or above ``cn0_ref_dbhz``, m.
    doppler_sigma_zenith_mps : range-rate sigma (from Doppler) likewise, m/s.
    cn0_ref_dbhz : C/N0 above which the sigma no longer shrinks.
    elevation_mask_deg : observations below are not used.
    use_receiver_std : use the receiver's reported standard deviations where present.
    pr_floor_m, doppler_floor_mps : zenith floors added (in quadrature, / sin el) to them.
    min_sigma_m : floor for sigmas taken from a gate (``Weighting.PREDICTED``), m.
    robust : M-estimator on pseudorange and Doppler factors; ``robust_k`` its width
        (whitened units; None takes 1.345 for Huber, 1.0 for Cauchy).
    """

    pr_sigma_zenith_m: float = 3.0
    doppler_sigma_zenith_mps: float = 0.1
    cn0_ref_dbhz: float = 45.0
    elevation_mask_deg: float = 10.0
    use_receiver_std: bool = True
    pr_floor_m: float = 0.7
    doppler_floor_mps: float = 0.05
    min_sigma_m: float = 0.5
    robust: RobustKernel = RobustKernel.NONE
    robust_k: float | None = None
    weighting: Weighting = Weighting.MODEL

    @property
    def kernel_width(self) -> float:
        if self.robust_k is not None:
            return float(self.robust_k)
        return _DEFAULT_K.get(self.robust, 0.0)

    @property
    def pr_rule(self) -> SigmaRule:
        """The pseudorange sigma rule (m) of these settings."""
        return SigmaRule(self.pr_sigma_zenith_m, self.pr_floor_m, self.cn0_ref_dbhz, self.use_receiver_std)

    @property
    def doppler_rule(self) -> SigmaRule:
        """The Doppler range-rate sigma rule (m/s) of these settings."""
        return SigmaRule(self.doppler_sigma_zenith_mps, self.doppler_floor_mps, self.cn0_ref_dbhz,
                         self.use_receiver_std)


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise (GTSAM ``PreintegrationCombinedParams``) and initial bias sigmas.

    accel_noise_mps2_rthz : accelerometer white noise density, m/s²/√Hz.
    gyro_noise_radps_rthz : gyroscope white noise density, rad/s/√Hz.
    accel_bias_rw_mps3_rthz, gyro_bias_rw_radps2_rthz : bias random-walk densities.
    integration_sigma_m : position integration uncertainty (GTSAM's integrationCovariance), m.
    accel_bias_prior_mps2, gyro_bias_prior_radps : initial bias sigmas.
    Defaults are consumer MEMS values inflated ~3× (the run cannot know the part).
    """

    accel_noise_mps2_rthz: float = 0.01
    gyro_noise_radps_rthz: float = 1.0e-3
    accel_bias_rw_mps3_rthz: float = 1.0e-3
    gyro_bias_rw_radps2_rthz: float = 1.0e-4
    integration_sigma_m: float = 1.0e-4
    accel_bias_prior_mps2: float = 0.1
    gyro_bias_prior_radps: float = 0.01


@dataclass(frozen=True)
class ClockNoise:
    """Receiver clock model: bias b and drift d with b_k = b_{k−1} + d_{k−1}·Δt + w_b, d_k = d_{k−1} + w_d.

    q_bias_s2_per_s : white frequency noise (variance of w_b per second), s²/s.
    q_drift_s2_per_s3 : drift random walk (variance of w_d per second), s²/s³.
    bias_prior_s, drift_prior_sps : initial sigmas (around the single-point clock).
    jump_threshold_s : a single-point clock step this far from the drift prediction is
        treated as a receiver clock jump (clock model and Doppler skipped for that epoch).
    Defaults are ~100× a TCXO (h0 = 2e-19, h−2 = 2e-20) to absorb steering and temperature.
    """

    q_bias_s2_per_s: float = 1.0e-17
    q_drift_s2_per_s3: float = 1.0e-17
    bias_prior_s: float = 1.0e-6
    drift_prior_sps: float = 1.0e-6
    jump_threshold_s: float = 1.0e-5


@dataclass(frozen=True)
class MotionNoise:
    """Motion models without an IMU, and wheel odometry.

    cv_accel_h_mps2_rthz, cv_accel_v_mps2_rthz : constant-velocity model: white acceleration
        densities, horizontal and vertical, m/s²/√Hz.
    cv_gyro_radps_rthz : attitude random walk of the constant-velocity model, rad/s/√Hz.
    odo_speed_sigma_mps : wheel speed sigma, m/s; odo_scale_sigma : relative speed error.
    odo_yaw_rate_sigma_radps : yaw rate sigma, rad/s.
    odo_lateral_sigma_mps, odo_vertical_sigma_mps : non-holonomic constraint (the car does not
        slide sideways or jump), as velocity sigmas, m/s.
    odo_tilt_sigma_radps : roll/pitch change rate allowed between epochs, rad/s.
    """

    cv_accel_h_mps2_rthz: float = 2.0
    cv_accel_v_mps2_rthz: float = 0.3
    cv_gyro_radps_rthz: float = 0.5
    odo_speed_sigma_mps: float = 0.1
    odo_scale_sigma: float = 0.02
    odo_yaw_rate_sigma_radps: float = 0.01
    odo_lateral_sigma_mps: float = 0.2
    odo_vertical_sigma_mps: float = 0.2
    odo_tilt_sigma_radps: float = 0.05


_MODEL_CACHE: dict[tuple[int, RobustKernel, float], gtsam.noiseModel.Base] = {}
_MODELS_BY_KERNEL: dict[tuple[RobustKernel, float], dict[int, gtsam.noiseModel.Base]] = {}
_CACHE_STEPS_PER_DECADE = 200  # sigmas are rounded to 1.2 % steps: far below their own uncertainty


def observation_model(sigma: float, noise: ObservationNoise) -> gtsam.noiseModel.Base:
    """A 1-D GTSAM noise model of ``sigma`` (rounded to 1.2 % steps and cached: models are
    immutable and an epoch needs dozens), wrapped in the configured robust kernel."""
    q = int(round(math.log10(sigma) * _CACHE_STEPS_PER_DECADE))
    key = (q, noise.robust, noise.kernel_width)
    model = _MODEL_CACHE.get(key)
    if model is None:
        model = _make_model(10.0 ** (q / _CACHE_STEPS_PER_DECADE), noise)
        if len(_MODEL_CACHE) < 100_000:
            _MODEL_CACHE[key] = model
    return model


def observation_models(sigma: NDArray, noise: ObservationNoise) -> list[gtsam.noiseModel.Base]:
    """:func:`observation_model` for every sigma of ``sigma`` (n,), one list."""
    q = np.rint(np.log10(np.asarray(sigma, dtype=np.float64)) * _CACHE_STEPS_PER_DECADE).astype(np.int64).tolist()
    # One dict per kernel keyed by the step alone: an epoch's lookups are one comprehension
    # without building key tuples (the models repeat: 200 steps per decade of sigma).
    cache = _MODELS_BY_KERNEL.setdefault((noise.robust, noise.kernel_width), {})
    try:
        return [cache[qi] for qi in q]
    except KeyError:
        pass
    for qi in q:
        if qi not in cache:
            model = _MODEL_CACHE.get((qi, noise.robust, noise.kernel_width))
            cache[qi] = model if model is not None else _make_model(10.0 ** (qi / _CACHE_STEPS_PER_DECADE), noise)
    return [cache[qi] for qi in q]


def _make_model(sigma: float, noise: ObservationNoise) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))
    if noise.robust is RobustKernel.NONE:
        return base
    k = noise.kernel_width
    if noise.robust is RobustKernel.HUBER:
        est = gtsam.noiseModel.mEstimator.Huber.Create(k)
    else:
        est = gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    return gtsam.noiseModel.Robust.Create(est, base)
