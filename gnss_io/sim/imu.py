"""Consumer-grade MEMS IMU error model: white noise, turn-on bias, bias random walk.

The model is the one GTSAM's ``CombinedImuFactor`` assumes, so its parameters can be passed
to ``PreintegrationCombinedParams`` unchanged (:meth:`ImuErrorParams.gtsam_hint`):

- measurement = truth + bias + white noise; white noise has continuous-time density
  ``*_noise_density`` (discrete σ = density·√rate);
- bias = turn-on bias (drawn once, σ ``*_turn_on_bias``) + random walk with density
  ``*_bias_rw`` (per-sample step σ = density·√Δt).

Default values are those of a typical smartphone/automotive MEMS part (BMI088/ICM-42688
class): accelerometer 150 µg/√Hz, gyroscope 0.01 °/s/√Hz, turn-on bias 2 mg and 0.05 °/s
after factory calibration. Scale-factor errors, axis misalignment, temperature effects and
vibration are not modelled.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from gnss_io.types import ImuSamples

__all__ = ["ImuErrorParams", "ImuErrors", "corrupt_imu"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ImuErrorParams:
    """Continuous-time IMU error densities and turn-on bias spreads (SI units)."""

    accel_noise_density_mps2_rthz: float = 1.5e-3
    gyro_noise_density_radps_rthz: float = 1.7e-4
    accel_bias_rw_mps3_rthz: float = 1.0e-4
    gyro_bias_rw_radps2_rthz: float = 5.0e-6
    accel_turn_on_bias_mps2: float = 0.02
    gyro_turn_on_bias_radps: float = 8.7e-4

    def gtsam_hint(self) -> str:
        """JSON of the matching ``PreintegrationCombinedParams`` entries (covariance diagonals)."""
        return json.dumps({
            "accelerometerCovariance": self.accel_noise_density_mps2_rthz ** 2,
            "gyroscopeCovariance": self.gyro_noise_density_radps_rthz ** 2,
            "biasAccCovariance": self.accel_bias_rw_mps3_rthz ** 2,
            "biasOmegaCovariance": self.gyro_bias_rw_radps2_rthz ** 2,
            "n_gravity": [0.0, 0.0, -9.81],
            "params": asdict(self),
        })

    @staticmethod
    def ideal() -> "ImuErrorParams":
        return ImuErrorParams(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ImuErrors:
    """The error realisation that was added, ``(K, 3)`` each (kept for tests and analysis)."""

    accel_bias_mps2: NDArray[np.float64]
    gyro_bias_radps: NDArray[np.float64]


def corrupt_imu(t_gps_s: NDArray, f_body_mps2: NDArray, w_body_radps: NDArray, params: ImuErrorParams,
                rng: np.random.Generator) -> tuple[ImuSamples, ImuErrors]:
    """Add noise and biases to exact IMU samples ``(K, 3)`` taken every ``t[1] − t[0]`` s."""
    k = len(t_gps_s)
    dt = float(t_gps_s[1] - t_gps_s[0]) if k > 1 else 0.01
    rate = 1.0 / dt
    ba0 = params.accel_turn_on_bias_mps2 * rng.standard_normal(3)
    bg0 = params.gyro_turn_on_bias_radps * rng.standard_normal(3)
    ba = ba0 + np.cumsum(params.accel_bias_rw_mps3_rthz * np.sqrt(dt) * rng.standard_normal((k, 3)), axis=0)
    bg = bg0 + np.cumsum(params.gyro_bias_rw_radps2_rthz * np.sqrt(dt) * rng.standard_normal((k, 3)), axis=0)
    na = params.accel_noise_density_mps2_rthz * np.sqrt(rate) * rng.standard_normal((k, 3))
    ng = params.gyro_noise_density_radps_rthz * np.sqrt(rate) * rng.standard_normal((k, 3))
    imu = ImuSamples(np.asarray(t_gps_s, np.float64).copy(), f_body_mps2 + ba + na, w_body_radps + bg + ng)
    return imu, ImuErrors(ba, bg)
