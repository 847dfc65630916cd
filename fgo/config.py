"""The smoother's settings: which solver, its window and thresholds, and the estimator's models.

:class:`SmootherConfig` configures the engines (:mod:`fgo.engines`), :class:`FgoConfig` the
estimator (:class:`fgo.smoother.FgoEstimator`): sensors used, priors, restarts, and the noise
models of :mod:`fgo.noise`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

from fgo.noise import ClockNoise, ImuNoise, MotionNoise, ObservationNoise

__all__ = ["SolverKind", "Factorization", "SmootherConfig", "FgoConfig"]


class SolverKind(Enum):
    """Which engine smooths (``--solver``; the value is the option's spelling)."""

    INCREMENTAL = "incremental"  # fixed-lag smoother on ISAM2 (FixedLagEngine), online
    IFL = "ifl"                  # gtsam.IncrementalFixedLagSmoother (same model; slower, see FixedLagEngine)
    BATCH = "batch"              # the incremental forward pass, then Levenberg-Marquardt over the whole graph


class Factorization(Enum):
    """ISAM2's linear solver (the value is GTSAM's name, ``ISAM2Params.setFactorization``)."""

    QR = "QR"              # on the Jacobians (default; see SmootherConfig)
    CHOLESKY = "CHOLESKY"  # on the normal equations


@dataclass(frozen=True)
class SmootherConfig:
    """Solver settings.

    lag_s : fixed-lag window, s. marginalize_every_s : time-stamp chunk (see module doc).
    relinearize_* : thresholds on the state update that trigger relinearisation
    (rad, m, m/s, m/s² and rad/s for the bias). relinearize_skip : updates between checks.
    wildfire_threshold : ISAM2 back-substitution threshold.
    factorization : ``Factorization.QR`` (default) or ``CHOLESKY``. GTSAM's GNSS factors take
    clocks in seconds, so clock states carry ~1e17 times the information of positions; Cholesky on
    the normal equations squares that conditioning and now and then reports an
    "indeterminate" system in urban data (measured: 1-6 restarts per 2-minute deep-urban run);
    QR on the Jacobians does not, for ~6 % more time.
    update_every_s : collect epochs and update the smoother once per this interval (0: every
    epoch). Epochs in between are predicted by the motion model (what the gate sees) and get
    their estimates at the next update; trades output latency for speed.
    key_interval_s : new states at most this often, s (0: at every epoch; ``None``, the
    default: :data:`fgo.carry.AUTO_KEY_INTERVAL_S` with an IMU and a lever arm declared, else
    0, see :func:`fgo.carry.resolve_key_interval`). An epoch less than this after the last key
    state is carried onto it by the IMU's prediction and its observations merged per signal
    (:mod:`fgo.carry`); epochs at 1 Hz or slower are all key states for any value below 1 s,
    and for ``fgo.carry.SETTLE_S`` after a (re)start or a GNSS gap every epoch is one.
    batch_max_iterations : Levenberg-Marquardt iterations for ``SolverKind.BATCH``.
    """

    lag_s: float = 5.0
    solver: SolverKind = SolverKind.INCREMENTAL
    marginalize_every_s: float = 1.0
    relinearize_rotation_rad: float = 0.005
    relinearize_position_m: float = 10.0
    relinearize_velocity_mps: float = 1.0
    relinearize_accel_bias_mps2: float = 0.05
    relinearize_gyro_bias_radps: float = 0.002
    relinearize_skip: int = 5
    wildfire_threshold: float = 0.001
    factorization: Factorization = Factorization.QR
    update_every_s: float = 1.0
    key_interval_s: float | None = None
    batch_max_iterations: int = 100


@dataclass(frozen=True)
class FgoConfig:
    """Everything the estimator needs besides the data.

    use_imu / use_odometry / use_doppler : switch sensors off even when the log has them.
    gate_doppler : an observation the gate excludes loses its Doppler factor too.
    init_* : prior sigmas of the first state (position per axis, m; velocity, m/s; yaw and
    roll/pitch, rad). align_speed_mps : with an IMU the smoother starts once the single-point
    speed reaches this (yaw from the velocity direction), or after ``max_static_wait_s`` at
    rest (yaw then unknown). level_sigma_rad : without IMU the body is kept level this tightly.
    max_prediction_s : an epoch without any GNSS factor is carried by the motion model alone;
    once no GNSS factor has been added for longer than this the smoother stops, and restarts
    from the next single-point fix (a MEMS IMU's prediction error grows as ½·b·t², ~20 m
    after 30 s with a 0.05 m/s² bias; the constant-velocity model's similarly with a turn).
    divergence_restart_m, divergence_restart_s : when the prediction stays farther than this
    (horizontally) from every single-point fix for longer than this, the smoother has left the
    data (e.g. a gate that keeps a consistent set of reflections and rejects the direct
    signals relative to a drifted prediction) and restarts from the fix. 200 m is 3× the
    worst single-point error on the Berlin drive (67.7 m): a smoother that far from every fix
    for 10 s is not following the receiver.
    static : the receiver does not move (a survey point, a reference station): every epoch
    gets a zero-velocity prior (``static_velocity_sigma_mps``) and a pose tie to the previous
    epoch (``static_position_sigma_m`` per √s, rotation likewise in rad), so the estimate
    averages the whole past instead of following each epoch's errors with the
    constant-velocity model's 2 m/s²/√Hz. With an IMU the smoother then starts at the first fix.
    position_covariance : read the newest epoch's pose marginal covariance from the smoother
    after each fixed-lag update, the filtering covariance the update's epochs share
    (``RunResult.p_sd_enu_m``; docs/fgo.md, "Position covariance").
    """

    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    obs: ObservationNoise = field(default_factory=ObservationNoise)
    imu: ImuNoise = field(default_factory=ImuNoise)
    clock: ClockNoise = field(default_factory=ClockNoise)
    motion: MotionNoise = field(default_factory=MotionNoise)
    use_imu: bool = True
    use_odometry: bool = True
    use_doppler: bool = True
    gate_doppler: bool = True
    init_position_sigma_m: float = 10.0
    init_velocity_sigma_mps: float = 0.5
    init_velocity_unknown_sigma_mps: float = 5.0
    init_yaw_sigma_rad: float = 0.2
    init_tilt_sigma_rad: float = 0.05
    align_speed_mps: float = 1.0
    max_static_wait_s: float = 30.0
    level_sigma_rad: float = 0.05
    max_prediction_s: float = 30.0
    divergence_restart_m: float = 200.0
    divergence_restart_s: float = 10.0
    static: bool = False
    static_velocity_sigma_mps: float = 0.01
    static_position_sigma_m: float = 0.01
    position_covariance: bool = True

