"""The smoother: GTSAM fixed-lag (incremental) or full batch, and the epoch-by-epoch graph builder.

:class:`FixedLagEngine` is a fixed-lag smoother on ``ISAM2`` (see its docstring for why not
``IncrementalFixedLagSmoother``): epochs older than ``lag_s`` are marginalised as Bayes-tree
leaves, in chunks of ``marginalize_every_s`` (the window holds between ``lag_s`` and
``lag_s + marginalize_every_s`` seconds).

- Relinearisation thresholds are per state type: pseudorange and Doppler factors are linear
  in the clocks and nearly linear in position (a 10 m error changes a range's linearisation
  by < 1e-5 m), so only attitude (which the IMU factors are sensitive to) is relinearised often.

The smoother is updated every ``update_every_s`` (default 1 s) with the epochs collected
since the last update; in between, epochs are predicted by the motion model (that is what
the gate sees, and the initial value of their states). Each epoch's estimate is recorded
twice: ``online`` (what was known at its own time: its update, or its prediction inside an
update batch) and ``smoothed`` (just before it leaves the window, having seen ``lag_s`` seconds
of the future). With ``SolverKind.BATCH`` every factor is also kept and the whole graph is
solved once more at the end by Levenberg-Marquardt (the offline optimum).

:class:`FgoEstimator` builds the graph: priors at the start, then per epoch the motion
factor (``CombinedImuFactor`` with an IMU, else a constant-velocity ``ImuFactor`` and, with
wheel odometry, a relative-pose factor), the clock model, and the kept pseudoranges and
Dopplers. See docs/fgo.md for the states and models.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields
from enum import Enum

import gtsam
import numpy as np
from numpy.typing import NDArray

from fgo.factors import (
    zero_clock_prior,
    ImuGrid,
    NavFrame,
    add_doppler_factors,
    add_pseudorange_factors,
    clock_dynamics_factors,
    constant_velocity_factor,
    cv_params,
    imu_params,
    level_attitude_rad,
    level_factor,
    normal_gravity_mps2,
    odometry_factor,
    odometry_increment,
    preintegrate_imu,
)
from fgo.keys import CLOCK_SYMBOLS, STATE_SYMBOLS, ZERO_BIAS_KEY, ZERO_CLOCK_KEY, EpochKeys
from fgo.noise import ClockNoise, ImuNoise, MotionNoise, ObservationNoise
from epochs.types import PredictedState, PredictionSource
from gnss_io.corrections import geometric_range_m
from plumbing.errors import FgoError
from gnss_io.types import SPEED_OF_LIGHT_MPS, ImuSamples, OdometrySamples

__all__ = [
    "SolverKind",
    "SmootherConfig",
    "FgoConfig",
    "EpochState",
    "EpochObservations",
    "FixedLagEngine",
    "IflEngine",
    "FgoEstimator",
    "SmootherFailure",
]

logger = logging.getLogger(__name__)

C = SPEED_OF_LIGHT_MPS


class SolverKind(Enum):
    INCREMENTAL = "incremental"  # fixed-lag smoother on ISAM2 (FixedLagEngine), online
    IFL = "ifl"                  # gtsam.IncrementalFixedLagSmoother (same model; slower, see FixedLagEngine)
    BATCH = "batch"              # the incremental forward pass, then Levenberg-Marquardt over the whole graph


class SmootherFailure(FgoError):
    """GTSAM could not solve the graph (e.g. an indeterminate system); the run resets."""


def _gtsam_message(err: Exception) -> str:
    """GTSAM's exception text without its multi-line explanation: the first sentence."""
    text = " ".join(str(err).split())
    return text.split(" Thrown when")[0][:160]


@dataclass(frozen=True)
class SmootherConfig:
    """Solver settings.

    lag_s : fixed-lag window, s. marginalize_every_s : time-stamp chunk (see module doc).
    relinearize_* : thresholds on the state update that trigger relinearisation
    (rad, m, m/s, m/s² and rad/s for the bias). relinearize_skip : updates between checks.
    wildfire_threshold : ISAM2 back-substitution threshold.
    factorization : ``"QR"`` (default) or ``"CHOLESKY"``. GTSAM's GNSS factors take clocks in
    seconds, so clock states carry ~1e17 times the information of positions; Cholesky on
    the normal equations squares that conditioning and now and then reports an
    "indeterminate" system in urban data (measured: 1-6 restarts per 2-minute deep-urban run);
    QR on the Jacobians does not, for ~6 % more time.
    update_every_s : collect epochs and update the smoother once per this interval (0: every
    epoch). Epochs in between are predicted by the motion model (what the gate sees) and get
    their estimates at the next update; trades output latency for speed.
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
    factorization: str = "QR"
    update_every_s: float = 1.0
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


@dataclass(frozen=True)
class EpochState:
    """Estimated (or predicted) state of one epoch, navigation frame.

    pose : ``T_nav_body``. v_nav_mps : (3,) body velocity. bias : IMU bias or None.
    clk_s : (S,) receiver clock per constellation, s. drift_sps : clock drift, s/s.
    """

    t_gps_s: float
    pose: gtsam.Pose3
    v_nav_mps: NDArray[np.float64]
    bias: gtsam.imuBias.ConstantBias | None
    clk_s: NDArray[np.float64]
    drift_sps: float


def _read_state(estimator, keys, t_gps_s: float, with_bias: bool, systems) -> EpochState:
    """One epoch's estimate from a GTSAM smoother (ISAM2 or IncrementalFixedLagSmoother: both
    have the ``calculateEstimate<Type>`` accessors)."""
    return EpochState(
        t_gps_s=t_gps_s,
        pose=estimator.calculateEstimatePose3(keys.pose),
        v_nav_mps=np.asarray(estimator.calculateEstimateVector(keys.velocity), dtype=np.float64),
        bias=estimator.calculateEstimateConstantBias(keys.bias) if with_bias else None,
        clk_s=np.array([estimator.calculateEstimateDouble(keys.clock(s)) for s in systems]),
        drift_sps=float(estimator.calculateEstimateDouble(keys.drift)),
    )


@dataclass(frozen=True)
class EpochObservations:
    """The observations an epoch adds to the graph (already gated).

    Pseudorange rows ``(m,)``: clock_system, pr_corrected_m, pr_sigma_m, sat_p_ecef_m.
    Doppler rows ``(q,)``: doppler_clock_system, doppler_hz, wavelength_m, doppler_sat_p_ecef_m,
    sat_v_ecef_mps, sat_clk_drift_sps, doppler_sigma_mps (m/s).
    spp_clk_m : (S,) the epoch's single-point clock per constellation (NaN unknown), used to
    detect receiver clock jumps.
    """

    clock_system: NDArray[np.str_]
    pr_corrected_m: NDArray[np.float64]
    pr_sigma_m: NDArray[np.float64]
    sat_p_ecef_m: NDArray[np.float64]
    doppler_clock_system: NDArray[np.str_]
    doppler_hz: NDArray[np.float64]
    wavelength_m: NDArray[np.float64]
    doppler_sat_p_ecef_m: NDArray[np.float64]
    sat_v_ecef_mps: NDArray[np.float64]
    sat_clk_drift_sps: NDArray[np.float64]
    doppler_sigma_mps: NDArray[np.float64]
    spp_clk_m: NDArray[np.float64]

    @property
    def n_factors(self) -> int:
        """Pseudorange plus Doppler rows (the GNSS factors the epoch adds, Doppler permitting)."""
        return int(self.pr_corrected_m.shape[0] + self.doppler_hz.shape[0])

    def without_gnss(self) -> "EpochObservations":
        """The same epoch with no pseudorange or Doppler row (a restart on priors alone)."""
        return EpochObservations(**{f.name: getattr(self, f.name) if f.name == "spp_clk_m" else getattr(self, f.name)[:0]
                                    for f in fields(self)})

    def finite(self) -> "EpochObservations":
        """Only rows whose every input is finite and whose sigma is positive.

        A NaN measurement, satellite state or sigma turns into NaN in the linear system and
        GTSAM reports it as an "indeterminate linear system" on a neighbouring key; such rows
        carry no information, so they are dropped here (a no-op on clean data).
        """
        if self.__dict__.get("_checked_finite"):  # already checked (run_fgo, then step)
            return self
        pr_ok = (np.isfinite(self.pr_corrected_m) & np.isfinite(self.pr_sigma_m) & (self.pr_sigma_m > 0)
                 & np.isfinite(self.sat_p_ecef_m).all(axis=1))
        d_ok = (np.isfinite(self.doppler_hz) & np.isfinite(self.wavelength_m) & np.isfinite(self.doppler_sigma_mps)
                & (self.doppler_sigma_mps > 0) & np.isfinite(self.doppler_sat_p_ecef_m).all(axis=1)
                & np.isfinite(self.sat_v_ecef_mps).all(axis=1) & np.isfinite(self.sat_clk_drift_sps))
        if pr_ok.all() and d_ok.all():
            object.__setattr__(self, "_checked_finite", True)  # a cache, not state: frozen otherwise
            return self
        pr_names = ("clock_system", "pr_corrected_m", "pr_sigma_m", "sat_p_ecef_m")
        return EpochObservations(**{
            f.name: getattr(self, f.name) if f.name == "spp_clk_m"
            else getattr(self, f.name)[pr_ok if f.name in pr_names else d_ok] for f in fields(self)})


# --------------------------------------------------------------------------- engine

class FixedLagEngine:
    """A fixed-lag smoother on ``gtsam.ISAM2``, plus the batch copy of the graph.

    Epochs older than ``lag_s`` are marginalised with ``ISAM2.marginalizeLeaves`` in whole
    chunks of ``marginalize_every_s``. ISAM2 orders the variables of new factors last and the
    constraint groups of :meth:`_groups` keep older chunks below newer ones, so in this
    chain-structured graph the oldest chunk is a set of Bayes-tree leaves and marginalising it
    touches only its cliques (~0.5 ms).
    ``gtsam.IncrementalFixedLagSmoother`` does the same job but constrains the ordering of
    *every* key at each marginalisation, which pushes the newest states away from the root:
    the next updates then re-eliminate the whole window (measured 20-40 ms per update at
    10 Hz with four constellations, instead of < 1 ms).
    """

    def __init__(self, config: SmootherConfig, systems: tuple[str, ...]):
        self.config = config
        self.systems = systems
        self._isam = gtsam.ISAM2(self._make_params(config, systems))
        self._window: dict[int, tuple[float, list[int]]] = {}  # epoch k -> (t, keys) still in the smoother
        self._latest_t = -math.inf
        self._t0: float | None = None
        self._chunk_of: dict[float, int] = {}
        self._updates = 0
        self.persistent_keys: list[int] = []
        self.keep_batch = config.solver is SolverKind.BATCH
        self.batch_graph = gtsam.NonlinearFactorGraph()
        self.batch_values = gtsam.Values()

    @staticmethod
    def _make_params(c: SmootherConfig, systems: tuple[str, ...]) -> gtsam.ISAM2Params:
        p = gtsam.ISAM2Params()
        th = gtsam.ISAM2ThresholdMap()
        th.insert((STATE_SYMBOLS["pose"], np.array([c.relinearize_rotation_rad] * 3 + [c.relinearize_position_m] * 3)))
        th.insert((STATE_SYMBOLS["velocity"], np.full(3, c.relinearize_velocity_mps)))
        th.insert((STATE_SYMBOLS["bias"], np.array([c.relinearize_accel_bias_mps2] * 3 + [c.relinearize_gyro_bias_radps] * 3)))
        th.insert(("z", np.full(6, 1.0)))
        th.insert((STATE_SYMBOLS["zero_clock"], np.array([1.0])))
        # Clock states enter linearly (seconds): never worth relinearising.
        th.insert((STATE_SYMBOLS["drift"], np.array([1.0])))
        for s in CLOCK_SYMBOLS.values():
            th.insert((s, np.array([1.0])))
        p.setRelinearizeThreshold(th)
        p.relinearizeSkip = c.relinearize_skip
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(c.wildfire_threshold))
        p.setFactorization(c.factorization)
        return p

    def dropped_by_update(self, t_gps_s: float) -> list[int]:
        """Epochs the next :meth:`update` removes by itself (none here; see :class:`IflEngine`)."""
        return []

    def _chunk(self, t_gps_s: float) -> int:
        # Memoised per time: every update asks again for each epoch of the window (~60).
        c = self._chunk_of.get(t_gps_s)
        if c is None:
            if self._t0 is None:
                self._t0 = t_gps_s
            c = int(math.floor((t_gps_s - self._t0) / self.config.marginalize_every_s + 1e-9))
            if len(self._chunk_of) > 100_000:
                self._chunk_of.clear()
            self._chunk_of[t_gps_s] = c
        return c

    def leaving(self, t_gps_s: float) -> list[int]:
        """Epochs to marginalise once the smoother has reached ``t_gps_s``: whole chunks of
        ``marginalize_every_s`` that ended more than ``lag_s`` ago."""
        if not self._window:
            return []
        latest = max(t_gps_s, self._latest_t)
        limit = self._chunk(latest - self.config.lag_s)  # chunks before this one have ended
        return sorted(k for k, (t, _) in self._window.items() if self._chunk(t) < limit)

    def update(self, epochs: list[tuple[int, float, list[int]]], graph: gtsam.NonlinearFactorGraph,
               values: gtsam.Values) -> None:
        """Add the factors and new states of ``epochs`` ((k, t, new keys), time order) in one update.

        Constraint groups keep the oldest chunks at the leaves of the Bayes tree (see
        :meth:`_groups`).
        """
        t_gps_s = epochs[-1][1]
        for k, t, keys in epochs:
            self._window[k] = (t, keys)
        self._latest_t = max(self._latest_t, t_gps_s)
        self._updates += 1
        groups = self._groups(newest=[k for k, _t, _keys in epochs])
        try:
            self._isam.update(graph, values, [], groups)
        except (RuntimeError, ValueError, IndexError) as err:
            raise SmootherFailure(f"GTSAM update at t = {t_gps_s:.3f} failed: {_gtsam_message(err)}") from None
        self._latest_t = max(self._latest_t, t_gps_s)
        if self.keep_batch:
            self.batch_graph.push_back(graph)
            self.batch_values.insert(values)

    def _groups(self, newest: list[int]) -> gtsam.KeyGroupMap:
        """Elimination constraint groups that keep older marginalisation chunks first.

        ``marginalizeLeaves`` removes a marginalised clique together with its whole subtree:
        a kept state eliminated before a marginalised one it is connected to hangs below it
        and is silently dropped (the next marginalisation then segfaults). Chunks are
        marginalised whole, so every re-elimination orders keys by chunk: each key's group is
        its chunk index relative to the oldest chunk in the window (the newest epochs have the
        highest; an update batch may span two chunks), the persistent keys come last. Within a
        chunk CCOLAMD is free. CCOLAMD needs every group id below the number of variables it
        orders (else it fails, or worse), so the ids are capped by the number of keys this
        update surely re-eliminates (the newest epochs and the one before).
        """
        first_new = min(newest)
        c0 = min(self._chunk(t) for t, _ in self._window.values())
        top = self._chunk(self._latest_t) - c0 + 1
        sure = sum(len(self._window[k][1]) for k in newest)
        if first_new - 1 in self._window:
            sure += len(self._window[first_new - 1][1])
        shift = max(top - (sure - 1), 0)
        groups = gtsam.KeyGroupMap()
        for _k, (t, keys) in self._window.items():
            g = max(self._chunk(t) - c0 - shift, 0)
            for key in keys:
                groups.insert2(key, g)
        for key in self.persistent_keys:
            groups.insert2(key, top - shift)
        return groups

    def marginalize(self, epochs: list[int]) -> None:
        """Marginalise the states of ``epochs`` (the oldest of the window)."""
        if not epochs:
            return
        leaf_keys = gtsam.KeyList()
        for k in epochs:
            for key in self._window[k][1]:
                leaf_keys.push_back(key)
        try:
            self._isam.marginalizeLeaves(leaf_keys)
        except (RuntimeError, ValueError, IndexError) as err:
            raise SmootherFailure(f"marginalising {len(epochs)} epochs failed: {_gtsam_message(err)}") from None
        for k in epochs:
            del self._window[k]

    def in_window(self) -> list[int]:
        return sorted(self._window)

    # Estimates -------------------------------------------------------------------------
    def state(self, keys: EpochKeys, t_gps_s: float, with_bias: bool) -> EpochState:
        try:
            return _read_state(self._isam, keys, t_gps_s, with_bias, self.systems)
        except (RuntimeError, IndexError, ValueError) as err:
            raise SmootherFailure(f"reading epoch {keys.k} from the smoother failed: {_gtsam_message(err)}") from None

    def solve_batch(self, initial: gtsam.Values) -> gtsam.Values:
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.batch_max_iterations)
        try:
            return gtsam.LevenbergMarquardtOptimizer(self.batch_graph, initial, params).optimize()
        except (RuntimeError, ValueError, IndexError) as err:
            raise SmootherFailure(f"batch optimisation failed: {_gtsam_message(err)}") from None


class IflEngine(FixedLagEngine):
    """The same interface on ``gtsam.IncrementalFixedLagSmoother`` (``SolverKind.IFL``).

    Keys are stamped with their epoch time; the smoother drops keys older than ``lag_s``
    inside ``update`` (every epoch), so :meth:`dropped_by_update` names them beforehand.
    """

    def __init__(self, config: SmootherConfig, systems: tuple[str, ...]):
        super().__init__(config, systems)
        self._ifl = gtsam.IncrementalFixedLagSmoother(config.lag_s, self._make_params(config, systems))
        self._isam = None

    def dropped_by_update(self, t_gps_s: float) -> list[int]:
        cutoff = max(t_gps_s, self._latest_t) - self.config.lag_s
        return sorted(k for k, (t, _) in self._window.items() if t < cutoff)

    def leaving(self, t_gps_s: float) -> list[int]:
        return []

    def update(self, epochs, graph, values) -> None:
        t_gps_s = epochs[-1][1]
        stamps = {key: t for _k, t, keys in epochs for key in keys}
        for key in self.persistent_keys:
            stamps[key] = t_gps_s
        dropped = self.dropped_by_update(t_gps_s)
        try:
            self._ifl.update(graph, values, stamps)
        except (RuntimeError, ValueError, IndexError) as err:
            raise SmootherFailure(f"GTSAM update at t = {t_gps_s:.3f} failed: {_gtsam_message(err)}") from None
        for k in dropped:
            del self._window[k]
        self._latest_t = max(self._latest_t, t_gps_s)
        for k, t, keys in epochs:
            self._window[k] = (t, keys)
        if self.keep_batch:
            self.batch_graph.push_back(graph)
            self.batch_values.insert(values)

    def state(self, keys: EpochKeys, t_gps_s: float, with_bias: bool) -> EpochState:
        try:
            return _read_state(self._ifl, keys, t_gps_s, with_bias, self.systems)
        except (RuntimeError, IndexError, ValueError) as err:
            raise SmootherFailure(f"reading epoch {keys.k} from the smoother failed: {_gtsam_message(err)}") from None


# --------------------------------------------------------------------------- estimator

class _Pending:
    """Factors, values and epochs collected for the next smoother update."""

    def __init__(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.states: list[tuple[int, EpochState, list[int]]] = []

    def add(self, k: int, state: EpochState, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
            new_keys: list[int]) -> None:
        self.graph.push_back(graph)
        self.values.insert(values)
        self.states.append((k, state, new_keys))


@dataclass
class _Segment:
    """One run of the smoother between resets."""

    engine: FixedLagEngine
    first_k: int


class FgoEstimator:
    """Builds the factor graph epoch by epoch; see the module docstring.

    Parameters
    ----------
    config : models and solver.
    systems : receiver-clock constellations (columns of every clock array).
    imu, odometry : sensor streams or None. lever_body_m : (3,) antenna in the body frame.
    """

    def __init__(self, config: FgoConfig, systems: tuple[str, ...], *, imu: ImuSamples | None = None,
                 odometry: OdometrySamples | None = None, lever_body_m: NDArray | None = None):
        if not systems:
            raise FgoError("no constellation with a receiver clock to estimate")
        self.config = config
        self.systems = systems
        self.imu = imu if (config.use_imu and imu is not None and len(imu) > 1) else None
        self._imu_fw = np.hstack([self.imu.f_body_mps2, self.imu.w_body_radps]) if self.imu is not None else None
        self._imu_grid: ImuGrid | None = None
        self.odometry = odometry if (config.use_odometry and odometry is not None and len(odometry) > 1) else None
        self.lever_body_m = np.zeros(3) if lever_body_m is None else np.asarray(lever_body_m, dtype=np.float64)
        self.frame: NavFrame | None = None
        self._imu_params = None
        self._cv_params = cv_params(config.motion) if self.imu is None else None
        self._segment: _Segment | None = None
        self._k = -1
        self._last: EpochState | None = None
        self._pending_pim = None
        self._pending_odo = None
        self._pending_odo_t = None
        self._pending = _Pending()
        self._antenna_cache: tuple[EpochState | None, NDArray | None] = (None, None)
        self._last_update_t = -math.inf
        self.online: dict[int, EpochState] = {}
        self.smoothed: dict[int, EpochState] = {}
        self.epoch_time: dict[int, float] = {}
        self.resets = 0
        self.clock_jumps = 0
        #: smoother epoch k -> why a segment began there: "start", "reset" (GTSAM failure,
        #: restarted from the prediction) or "restart" (after an outage, from a fix).
        self.segment_starts: dict[int, str] = {}
        self._jump_t: float | None = None   # epoch time of the detected clock jump
        self._checked_t: float | None = None  # epoch time whose clock was checked for a jump
        self._all_segments: list[_Segment] = []

    def prepare(self, epoch_times_s: NDArray) -> None:
        """Precompute the IMU pieces between the given epoch times (optional; a speed-up)."""
        if self.imu is not None:
            self._imu_grid = ImuGrid.build(self.imu.t_gps_s, self._imu_fw, np.asarray(epoch_times_s, dtype=np.float64))

    def _preintegrate(self, bias: gtsam.imuBias.ConstantBias, t0: float, t1: float):
        pim = gtsam.PreintegratedCombinedMeasurements(self._imu_params, bias)
        if self._imu_grid is None or not self._imu_grid.integrate(pim, t0, t1):
            preintegrate_imu(pim, self.imu.t_gps_s, self._imu_fw, t0, t1)
        return pim

    @property
    def started(self) -> bool:
        return self._segment is not None

    @property
    def has_imu(self) -> bool:
        return self.imu is not None

    @property
    def yaw_rad(self) -> float | None:
        """Heading of the latest estimate (rad, ENU, from east), None before the first start."""
        return None if self._last is None else float(self._last.pose.rotation().yaw())

    @property
    def last_k(self) -> int:
        """Smoother epoch number of the latest start()/step()."""
        return self._k

    # ------------------------------------------------------------------ start
    def start(self, t_gps_s: float, p_ecef_m: NDArray, v_ecef_mps: NDArray, clk_m: NDArray, drift_mps: float,
              obs: EpochObservations, *, frame: NavFrame | None = None, yaw_rad: float | None = None,
              velocity_sigma_mps: float | None = None, reason: str = "start") -> EpochState:
        """First epoch: priors from a single-point fix (antenna ``p_ecef_m``, ``v_ecef_mps``,
        clocks ``clk_m`` (S,) and drift in metres) plus the epoch's pseudoranges.

        ``yaw_rad`` (heading of body x, ENU, counter-clockwise from east) defaults to the
        direction of ``v_ecef_mps`` when it is fast enough, else unknown (σ = π).
        ``velocity_sigma_mps`` overrides the velocity prior sigma (e.g. a velocity from
        position differences); the yaw prior then widens to match (σ_v / speed).
        ``reason`` is recorded in :attr:`segment_starts` (``"restart"`` after an outage).
        A smoother still running is closed first.
        """
        if self._segment is not None:
            self.stop()
        cfg = self.config
        if self.frame is None:
            self.frame = frame if frame is not None else NavFrame.at(p_ecef_m)
            if self.imu is not None:
                self._imu_params = imu_params(cfg.imu, normal_gravity_mps2(self.frame.lat0_rad, self.frame.h0_m))
        fr = self.frame
        v_nav = fr.vec_to_nav(v_ecef_mps) if np.all(np.isfinite(v_ecef_mps)) else None
        roll = pitch = 0.0
        if self.imu is not None:
            sel = (self.imu.t_gps_s > t_gps_s - 1.0) & (self.imu.t_gps_s <= t_gps_s)
            if sel.any():
                roll, pitch = level_attitude_rad(self.imu.f_body_mps2[sel].mean(axis=0))
        yaw_sigma = cfg.init_yaw_sigma_rad
        if yaw_rad is None:
            speed = float(np.hypot(v_nav[0], v_nav[1])) if v_nav is not None else 0.0
            if speed >= cfg.align_speed_mps:
                yaw_rad = float(np.arctan2(v_nav[1], v_nav[0]))
                if velocity_sigma_mps is not None:
                    yaw_sigma = max(yaw_sigma, min(math.atan2(velocity_sigma_mps, speed), math.pi))
            else:
                yaw_rad, yaw_sigma = 0.0, math.pi
        R = gtsam.Rot3.Ypr(yaw_rad, pitch, roll)
        p_body_nav = fr.to_nav(p_ecef_m) - R.matrix() @ self.lever_body_m
        pose = gtsam.Pose3(R, p_body_nav)
        vel = v_nav if v_nav is not None else np.zeros(3)
        v_sigma = cfg.init_velocity_sigma_mps if v_nav is not None else cfg.init_velocity_unknown_sigma_mps
        if v_nav is not None and velocity_sigma_mps is not None:
            v_sigma = float(velocity_sigma_mps)
        clk_known = np.isfinite(clk_m)
        fill = float(np.nanmean(clk_m)) if clk_known.any() else 0.0
        clk_s = np.where(clk_known, clk_m, fill) / C
        drift_sps = float(drift_mps) / C if np.isfinite(drift_mps) else 0.0
        bias = gtsam.imuBias.ConstantBias() if self.imu is not None else None
        state = EpochState(t_gps_s, pose, vel, bias, clk_s, drift_sps)
        return self._begin_checked(state, obs, yaw_sigma, v_sigma, clk_known, reason)

    def stop(self) -> None:
        """End the current smoother segment (its estimates are kept); :meth:`start` begins
        the next one. Used when an outage outlasts ``FgoConfig.max_prediction_s``."""
        self._flush_keeping_predictions()
        self._close_segment()

    def _flush_keeping_predictions(self) -> None:
        """Flush the pending epochs; if GTSAM fails there, they keep their predictions."""
        try:
            self.flush()
        except SmootherFailure as err:
            logger.warning("%s; keeping predictions for the last epochs", err)
            for k, st, _keys in self._pending.states:
                self.online.setdefault(k, st)
        self._pending = _Pending()

    def _begin_checked(self, state: EpochState, obs: EpochObservations, yaw_sigma: float, v_sigma: float,
                       clk_known: NDArray[np.bool_], reason: str) -> EpochState:
        """:meth:`_begin_segment`, retried on priors alone if GTSAM fails on the epoch's
        observations (a prior-only start is well posed). If even that fails the estimator
        stays stopped at the given state; the run starts again at the next fix."""
        for attempt in (obs.finite(), obs.without_gnss()):
            try:
                est = self._begin_segment(state, attempt, yaw_sigma, v_sigma, clk_known)
            except SmootherFailure as err:
                logger.warning("%s; starting the smoother again without this epoch's observations", err)
                self._pending = _Pending()
                self._segment = None
                continue
            self.segment_starts[self._k] = reason
            return est
        self.online.setdefault(self._k, state)
        self._last = state
        return state

    def _begin_segment(self, state: EpochState, obs: EpochObservations, yaw_sigma: float, v_sigma: float,
                       clk_known: NDArray[np.bool_]) -> EpochState:
        cfg = self.config
        self._k += 1
        k = self._k
        keys = EpochKeys(k)
        engine_cls = IflEngine if cfg.smoother.solver is SolverKind.IFL else FixedLagEngine
        engine = engine_cls(cfg.smoother, self.systems)
        self._segment = _Segment(engine, k)
        self._all_segments.append(self._segment)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        tilt, pos = cfg.init_tilt_sigma_rad, cfg.init_position_sigma_m
        # Pose3 tangent order: rotation (roll, pitch, yaw about body axes), then translation.
        graph.add(gtsam.PriorFactorPose3(keys.pose, state.pose,
                                         gtsam.noiseModel.Diagonal.Sigmas(np.array([tilt, tilt, yaw_sigma, pos, pos, pos]))))
        if cfg.static:
            state = EpochState(state.t_gps_s, state.pose, np.zeros(3), state.bias, state.clk_s, state.drift_sps)
            v_sigma = cfg.static_velocity_sigma_mps
        graph.add(gtsam.PriorFactorVector(keys.velocity, state.v_nav_mps, gtsam.noiseModel.Isotropic.Sigma(3, v_sigma)))
        for j, s in enumerate(self.systems):
            sig = cfg.clock.bias_prior_s if clk_known[j] else 1e3 * cfg.clock.bias_prior_s
            graph.add(gtsam.PriorFactorDouble(keys.clock(s), float(state.clk_s[j]), gtsam.noiseModel.Isotropic.Sigma(1, sig)))
            values.insert(j=keys.clock(s), c=float(state.clk_s[j]))
        graph.add(gtsam.PriorFactorDouble(keys.drift, state.drift_sps,
                                          gtsam.noiseModel.Isotropic.Sigma(1, cfg.clock.drift_prior_sps)))
        values.insert(keys.pose, state.pose)
        values.insert(keys.velocity, state.v_nav_mps)
        values.insert(j=keys.drift, c=float(state.drift_sps))
        new_keys = [keys.pose, keys.velocity, keys.drift, *keys.clocks(self.systems)]
        # The zero clock of the Doppler factors (fgo.factors.add_doppler_factors): one key for
        # the whole run, kept at the root of the Bayes tree with the newest states.
        graph.add(zero_clock_prior())
        values.insert(j=ZERO_CLOCK_KEY, c=0.0)
        engine.persistent_keys = [ZERO_CLOCK_KEY]
        if self.imu is not None:
            sig = np.array([cfg.imu.accel_bias_prior_mps2] * 3 + [cfg.imu.gyro_bias_prior_radps] * 3)
            bias = state.bias if state.bias is not None else gtsam.imuBias.ConstantBias()
            graph.add(gtsam.PriorFactorConstantBias(keys.bias, bias, gtsam.noiseModel.Diagonal.Sigmas(sig)))
            values.insert(keys.bias, bias)
            new_keys.append(keys.bias)
        else:
            graph.add(gtsam.PriorFactorConstantBias(ZERO_BIAS_KEY, gtsam.imuBias.ConstantBias(),
                                                    gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
            values.insert(ZERO_BIAS_KEY, gtsam.imuBias.ConstantBias())
            engine.persistent_keys.append(ZERO_BIAS_KEY)
            graph.add(level_factor(keys, cfg.level_sigma_rad))
        self._add_gnss(graph, values, new_keys, keys, state, obs)
        self.epoch_time[k] = state.t_gps_s
        self._pending = _Pending()
        self._pending.add(k, state, graph, values, new_keys)
        self._prev_values = values
        return self._flush()

    # ------------------------------------------------------------------ predict
    def predict(self, t_gps_s: float) -> EpochState:
        """State expected at ``t_gps_s`` from the last estimate and the motion model."""
        if self._last is None:
            raise FgoError("predict() before start()")
        last = self._last
        dt = t_gps_s - last.t_gps_s
        if self.imu is not None:
            pim = self._preintegrate(last.bias, last.t_gps_s, t_gps_s)
            self._pending_pim = (t_gps_s, pim)
            nav = pim.predict(gtsam.NavState(last.pose, last.v_nav_mps), last.bias)
            pose, vel = nav.pose(), np.asarray(nav.velocity())
        elif self.odometry is not None and self._odometry_covers(last.t_gps_s, t_gps_s):
            dyaw, dp, speed = odometry_increment(self.odometry, last.t_gps_s, t_gps_s)
            self._pending_odo, self._pending_odo_t = (dyaw, dp, speed), t_gps_s
            pose = last.pose.compose(gtsam.Pose3(gtsam.Rot3.Yaw(dyaw), dp))
            w = float(np.interp(t_gps_s, self.odometry.t_gps_s, self.odometry.speed_mps))
            vel = pose.rotation().matrix() @ np.array([w, 0.0, 0.0])
        else:
            pose = gtsam.Pose3(last.pose.rotation(), last.pose.translation() + last.v_nav_mps * dt)
            vel = last.v_nav_mps
        clk = last.clk_s + last.drift_sps * dt
        return EpochState(t_gps_s, pose, vel, last.bias, clk, last.drift_sps)

    def _odometry_covers(self, t0: float, t1: float) -> bool:
        t = self.odometry.t_gps_s
        return bool(t[0] <= t0 + 0.5 and t[-1] >= t1 - 0.5)

    def antenna_ecef(self, state: EpochState) -> tuple[NDArray, NDArray]:
        """Antenna position and velocity in ECEF (m, m/s) of a navigation-frame state."""
        R = state.pose.rotation().matrix()
        p_nav = state.pose.translation() + R @ self.lever_body_m
        return self.frame.to_ecef(p_nav), self.frame.vec_to_ecef(state.v_nav_mps)

    def predicted_state(self, state: EpochState) -> PredictedState:
        """The gate's view of a predicted state (ECEF, antenna, clocks in metres)."""
        p, v = self.antenna_ecef(state)
        self._antenna_cache = (state, p)
        return PredictedState(state.t_gps_s, PredictionSource.SMOOTHER, p, v, self.systems, state.clk_s * C,
                              clk_drift_mps=state.drift_sps * C)

    # ------------------------------------------------------------------ step
    def step(self, pred: EpochState, obs: EpochObservations) -> EpochState:
        """Add the epoch at ``pred.t_gps_s`` (``pred`` from :meth:`predict`).

        Returns the estimate (after the smoother update) or, between updates
        (``update_every_s``), the prediction. On a GTSAM failure the smoother restarts at this
        epoch from ``pred`` (counted in :attr:`resets`).
        """
        try:
            return self._step(pred, obs.finite())
        except SmootherFailure as err:
            self.resets += 1
            log = logger.warning if self.resets <= 3 else logger.debug
            log("%s; restarting the smoother from the prediction%s", err,
                " (further restarts are logged at debug level)" if self.resets == 3 else "")
            for k, st, _keys in self._pending.states:
                self.online.setdefault(k, st)
            self._pending = _Pending()
            self._close_segment()
            clk_known = np.ones(len(self.systems), dtype=bool)
            return self._begin_checked(pred, obs, self.config.init_yaw_sigma_rad, self.config.init_velocity_sigma_mps,
                                       clk_known, "reset")

    def check_clock_jump(self, pred: EpochState, clock_system: NDArray, pr_corrected_m: NDArray,
                         sat_p_ecef_m: NDArray, spp_clk_m: NDArray, spp_p_ecef_m: NDArray | None = None) -> EpochState:
        """Detect a receiver clock jump at ``pred.t_gps_s`` and re-initialise the clocks.

        The offset per constellation is the single-point clock minus the predicted one where
        the epoch has a fix, else the median pseudorange residual at the predicted state
        (common to all satellites of a jump, robust to a few NLOS ones). If any offset
        exceeds ``ClockNoise.jump_threshold_s`` (10 µs = 3 km: far beyond position or
        multipath errors, far below a 1 ms step) the epoch is a jump: every clock moves by its
        offset (constellations without one by the median of the others, a jump being common
        to the receiver), :meth:`step` drops the clock continuity for this epoch and the
        counter :attr:`clock_jumps` increases. Returns ``pred`` or the corrected prediction.
        Call it before the gate sees the prediction (else a jump looks like every satellite
        being wrong); :meth:`step` calls it itself if it was not called for this epoch.
        ``spp_p_ecef_m`` (3,), the epoch's single-point antenna position if any: a clock step
        leaves it where the prediction is, while a prediction that drifted away (an estimate
        off by kilometres) moves it by as much as the clock offset. So it is a jump only if the
        fix lies within a tenth of c·offset of the prediction (1 ms: 30 km; real positions
        agree to metres).
        """
        t = pred.t_gps_s
        self._checked_t = t
        with np.errstate(invalid="ignore"):
            offset = np.asarray(spp_clk_m, dtype=np.float64) / C - pred.clk_s
        clock_system = np.asarray(clock_system)
        if clock_system.size and not np.all(np.isfinite(offset)):
            p_ant = self.antenna_ecef(pred)[0]
            clk_of_row = np.zeros(clock_system.shape[0])
            for j, s in enumerate(self.systems):
                clk_of_row[clock_system == s] = pred.clk_s[j]
            with np.errstate(invalid="ignore"):
                res_s = (np.asarray(pr_corrected_m) - geometric_range_m(rx_ecef_m=p_ant, sat_ecef_m=sat_p_ecef_m)) / C - clk_of_row
            for j, s in enumerate(self.systems):
                sel = (clock_system == s) & np.isfinite(res_s)
                if not np.isfinite(offset[j]) and sel.any():
                    offset[j] = float(np.median(res_s[sel]))
        known = np.isfinite(offset)
        if not known.any() or float(np.max(np.abs(offset[known]))) <= self.config.clock.jump_threshold_s:
            return pred
        if spp_p_ecef_m is not None and np.all(np.isfinite(spp_p_ecef_m)):
            moved_m = float(np.linalg.norm(np.asarray(spp_p_ecef_m) - self.antenna_ecef(pred)[0]))
            if moved_m > 0.1 * C * float(np.max(np.abs(offset[known]))):
                return pred
        offset = np.where(known, offset, float(np.median(offset[known])))
        self.clock_jumps += 1
        self._jump_t = t
        logger.info("receiver clock jump at t = %.3f (%.3g s)", t, float(np.max(np.abs(offset))))
        return EpochState(t, pred.pose, pred.v_nav_mps, pred.bias, pred.clk_s + offset, pred.drift_sps)

    def flush(self) -> None:
        """Run the smoother on epochs collected since the last update (if any)."""
        if self._segment is not None and self._pending.states:
            self._flush()

    def _flush(self) -> EpochState:
        seg, pend = self._segment, self._pending
        eng = seg.engine
        t_last = pend.states[-1][1].t_gps_s
        with_bias = self.imu is not None
        for k in eng.dropped_by_update(t_last):
            self.smoothed[k] = eng.state(EpochKeys(k), self.epoch_time[k], with_bias)
        eng.update([(k, st.t_gps_s, keys) for k, st, keys in pend.states], pend.graph, pend.values)
        # Online estimate: what the system knows at each epoch's time. Epochs inside an update
        # batch only had their prediction then; the batch's last epoch has the update.
        for k, st, _keys in pend.states[:-1]:
            self.online[k] = st
        k_last, st_last, _keys = pend.states[-1]
        est = eng.state(EpochKeys(k_last), st_last.t_gps_s, with_bias)
        self.online[k_last] = est
        leaving = eng.leaving(t_last)
        for k in leaving:
            self.smoothed[k] = eng.state(EpochKeys(k), self.epoch_time[k], with_bias)
        eng.marginalize(leaving)
        self._last = est
        self._last_update_t = t_last
        self._pending = _Pending()
        return est

    def _step(self, pred: EpochState, obs: EpochObservations) -> EpochState:
        cfg = self.config
        last = self._last
        prev = EpochKeys(self._k)
        self._k += 1
        k = self._k
        keys = EpochKeys(k)
        t = pred.t_gps_s
        dt = t - last.t_gps_s
        if dt <= 0:
            raise FgoError(f"epoch times must increase (t = {t:.3f} after {last.t_gps_s:.3f})")

        # Receiver clock jump (see check_clock_jump): clocks re-initialised, continuity dropped.
        if self._checked_t != t:
            pred = self.check_clock_jump(pred, obs.clock_system, obs.pr_corrected_m, obs.sat_p_ecef_m, obs.spp_clk_m)
        jump = self._jump_t == t

        # Doubles go in by keyword: pybind then rejects the ~45 other overloads of insert
        # by name, 3x faster than by trying to convert the value to each type.
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(keys.pose, pred.pose)
        values.insert(keys.velocity, pred.v_nav_mps)
        values.insert(j=keys.drift, c=float(pred.drift_sps))
        for j, s in enumerate(self.systems):
            values.insert(j=keys.clock(s), c=float(pred.clk_s[j]))
        new_keys = [keys.pose, keys.velocity, keys.drift, *keys.clocks(self.systems)]
        if self.imu is not None:
            t_pim, pim = self._pending_pim if self._pending_pim is not None else (None, None)
            if t_pim != t:
                pim = self._preintegrate(last.bias, last.t_gps_s, t)
            graph.add(gtsam.CombinedImuFactor(prev.pose, prev.velocity, keys.pose, keys.velocity, prev.bias, keys.bias, pim))
            values.insert(j=keys.bias, constant_bias=pred.bias)  # by keyword, as the doubles: 32 -> 12 us
            new_keys.append(keys.bias)
        else:
            graph.add(constant_velocity_factor(prev, keys, dt, self._cv_params))
            graph.add(level_factor(keys, cfg.level_sigma_rad))
        if cfg.static:
            graph.add(gtsam.PriorFactorVector(keys.velocity, np.zeros(3),
                                              gtsam.noiseModel.Isotropic.Sigma(3, cfg.static_velocity_sigma_mps)))
            tie = gtsam.noiseModel.Isotropic.Sigma(6, cfg.static_position_sigma_m * math.sqrt(dt))
            graph.add(gtsam.BetweenFactorPose3(prev.pose, keys.pose, gtsam.Pose3(), tie))
        if self.odometry is not None and self._odometry_covers(last.t_gps_s, t):
            graph.add(odometry_factor(prev, keys, self.odometry, last.t_gps_s, t, cfg.motion,
                                      increment=self._pending_odo if self._pending_odo_t == t else None))
        lin = gtsam.Values(self._prev_values)
        lin.insert(values)
        for f in clock_dynamics_factors(prev, keys, self.systems, dt, cfg.clock, lin, bias_continuity=not jump):
            graph.add(f)
        if jump:
            # The re-initialised clocks get a prior (the offset estimate is good to the
            # prediction's range error, far inside 1 µs = 300 m): a constellation without
            # observations at this epoch would otherwise have no factor tying its new clock.
            for j, s in enumerate(self.systems):
                graph.add(gtsam.PriorFactorDouble(keys.clock(s), float(pred.clk_s[j]),
                                                  gtsam.noiseModel.Isotropic.Sigma(1, cfg.clock.bias_prior_s)))
        self._prev_values = values
        self._add_gnss(graph, values, new_keys, keys, pred, obs)
        self._pending_pim = None
        self.epoch_time[k] = t
        self._pending.add(k, pred, graph, values, new_keys)
        if t - self._last_update_t >= cfg.smoother.update_every_s - 1e-9:
            return self._flush()
        self._last = pred
        return pred

    def _add_gnss(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, new_keys: list[int],
                  keys: EpochKeys, pred: EpochState, obs: EpochObservations) -> None:
        cfg = self.config
        if obs.pr_corrected_m.shape[0]:
            cur = {s: keys.clock(s) for s in self.systems}
            clock_keys = [cur[s] for s in obs.clock_system.tolist()]
            add_pseudorange_factors(graph, keys.pose, clock_keys, obs.pr_corrected_m, obs.sat_p_ecef_m,
                                    obs.pr_sigma_m, self.lever_body_m, self.frame, cfg.obs)
        if not cfg.use_doppler or obs.doppler_hz.shape[0] == 0:
            return
        cached_state, cached_p = self._antenna_cache
        rx_ecef = cached_p if cached_state is pred else self.antenna_ecef(pred)[0]
        add_doppler_factors(graph, keys, obs.doppler_hz, obs.wavelength_m, obs.doppler_sat_p_ecef_m,
                            obs.sat_v_ecef_mps, obs.sat_clk_drift_sps, rx_ecef, self.lever_body_m,
                            self._omega_body(pred), obs.doppler_sigma_mps, self.frame, cfg.obs)

    def _omega_body(self, state: EpochState) -> NDArray:
        """Body angular rate at the epoch (rad/s): gyro minus bias, else odometry yaw rate."""
        t = state.t_gps_s
        if self.imu is not None:
            fw = self._imu_grid.at(t) if self._imu_grid is not None else np.array(
                [np.interp(t, self.imu.t_gps_s, self._imu_fw[:, j]) for j in range(6)])
            return fw[3:] - state.bias.gyroscope()
        if self.odometry is not None:
            return np.array([0.0, 0.0, float(np.interp(t, self.odometry.t_gps_s, self.odometry.yaw_rate_radps))])
        return np.zeros(3)

    # ------------------------------------------------------------------ bookkeeping
    def _close_segment(self) -> None:
        """Freeze the estimates of the epochs still in the window of the current segment."""
        seg = self._segment
        if seg is None:
            return
        for k in seg.engine.in_window():
            if k not in self.smoothed:
                try:
                    self.smoothed[k] = seg.engine.state(EpochKeys(k), self.epoch_time[k], self.imu is not None)
                except (SmootherFailure, RuntimeError):
                    if k in self.online:
                        self.smoothed[k] = self.online[k]
        self._segment = None

    def finish(self) -> dict[int, EpochState]:
        """End the run: returns the final estimate per smoother epoch (smoothed or batch)."""
        self._flush_keeping_predictions()
        self._close_segment()
        for k, st in self.online.items():  # epochs lost to a failed update keep their prediction
            self.smoothed.setdefault(k, st)
        if self.config.smoother.solver is not SolverKind.BATCH:
            return dict(self.smoothed)
        out = dict(self.smoothed)
        for seg in self._all_segments:
            eng = seg.engine
            ks = [k for k in out if k >= seg.first_k and (k < self._next_first(seg))
                  and eng.batch_values.exists(EpochKeys(k).pose)]
            if not ks:
                continue
            # Start from the smoothed states (the initial guesses for everything else).
            initial = gtsam.Values(eng.batch_values)
            for k in ks:
                self._update_state(initial, EpochKeys(k), out[k])
            try:
                result = eng.solve_batch(initial)
            except SmootherFailure as err:
                logger.warning("%s; keeping the fixed-lag estimates of epochs %d-%d", err, ks[0], ks[-1])
                continue
            for k in ks:
                out[k] = self._read_state(result, EpochKeys(k), out[k].t_gps_s)
        return out

    def _next_first(self, seg: _Segment) -> int:
        later = [s.first_k for s in self._all_segments if s.first_k > seg.first_k]
        return min(later) if later else self._k + 1

    def _update_state(self, values: gtsam.Values, keys: EpochKeys, s: EpochState) -> None:
        values.update(keys.pose, s.pose)
        values.update(keys.velocity, s.v_nav_mps)
        values.update(j=keys.drift, c=float(s.drift_sps))
        for j, sys_ in enumerate(self.systems):
            values.update(j=keys.clock(sys_), c=float(s.clk_s[j]))
        if self.imu is not None:
            values.update(keys.bias, s.bias)

    def _read_state(self, values: gtsam.Values, keys: EpochKeys, t: float) -> EpochState:
        return EpochState(
            t_gps_s=t, pose=values.atPose3(keys.pose), v_nav_mps=np.asarray(values.atVector(keys.velocity)),
            bias=values.atConstantBias(keys.bias) if self.imu is not None else None,
            clk_s=np.array([values.atDouble(keys.clock(s)) for s in self.systems]),
            drift_sps=float(values.atDouble(keys.drift)),
        )
