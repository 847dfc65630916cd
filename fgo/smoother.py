"""The estimator: the factor graph built epoch by epoch, on one of the engines of :mod:`fgo.engines`.

:class:`FgoEstimator` builds the graph: priors at the start, then per epoch the motion
factor (``CombinedImuFactor`` with an IMU, else a constant-velocity ``ImuFactor`` and, with
wheel odometry, a relative-pose factor), the clock model, and the kept pseudoranges and
Dopplers (:class:`EpochObservations`). See docs/fgo.md for the states and models.

The smoother is updated every ``update_every_s`` (default 1 s) with the epochs collected
since the last update (with key states, :mod:`fgo.carry`, at the last epoch carried onto
a key state: see :meth:`FgoEstimator._update_ends_bucket`); in between, epochs are predicted
by the motion model (that is what the gate sees, and the initial value of their states). Each
epoch's estimate is recorded
twice: ``online`` (what was known at its own time: its update, or its prediction inside an
update batch) and ``smoothed`` (just before it leaves the window, having seen ``lag_s`` seconds
of the future). With ``SolverKind.BATCH`` every factor is also kept and the whole graph is
solved once more at the end by Levenberg-Marquardt (the offline optimum). A GTSAM failure
(:class:`~fgo.engines.SmootherFailure`) ends the segment; the estimator starts a new one
(:class:`SegmentStart`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields
from enum import StrEnum

import gtsam
import numpy as np
import pymap3d
from numpy.typing import NDArray

from epochs.types import PredictedState, PredictionSource
from fgo.carry import SETTLE_S, CarryBucket, KeyAnchor, carried_rows, carry_state, carry_states, resolve_key_interval
from fgo.config import FgoConfig, SolverKind
from fgo.engines import EpochState, FixedLagEngine, IflEngine, SmootherFailure
from fgo.factors import (
    ImuGrid,
    add_doppler_factors,
    add_pseudorange_factors,
    clock_dynamics_factors,
    constant_velocity_factor,
    cv_params,
    ecef_T_nav_pose,
    imu_params,
    level_attitude_rad,
    level_factor,
    normal_gravity_mps2,
    odometry_factor,
    odometry_increment,
    preintegrate_imu,
    sorted_unique,
    zero_clock_prior,
)
from fgo.keys import ZERO_BIAS_KEY, ZERO_CLOCK_KEY, EpochKeys
from gnss_io.corrections import geometric_range_m
from gnss_io.frames import EnuFrame, r_ecef_enu
from gnss_io.types import SPEED_OF_LIGHT_MPS, ImuSamples, OdometrySamples
from plumbing.errors import FgoError

__all__ = ["SegmentStart", "EpochObservations", "FgoEstimator", "usable_rows"]

logger = logging.getLogger(__name__)

C = SPEED_OF_LIGHT_MPS


class SegmentStart(StrEnum):
    """Why a smoother segment began at an epoch (:attr:`FgoEstimator.segment_starts`)."""

    START = "start"      # the run's first start, from a single-point fix
    RESET = "reset"      # GTSAM failed: started again from the prediction
    RESTART = "restart"  # after an outage or a divergence, from a fix


@dataclass(frozen=True)
class EpochObservations:
    """The observations an epoch adds to the graph (already gated).

    Pseudorange rows ``(m,)``: clock_system, pr_corrected_m, pr_sigma_m, sat_p_ecef_m, sat_id.
    Doppler rows ``(q,)``: doppler_clock_system, doppler_hz, wavelength_m, doppler_sat_p_ecef_m,
    sat_v_ecef_mps, sat_clk_drift_sps, doppler_sigma_mps (m/s), doppler_sat_id. ``sat_id``
    names the row's signal (one per satellite: the epoch stream's candidates), so that rows of
    epochs carried onto one key state merge per signal (:mod:`fgo.carry`).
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
    sat_id: NDArray[np.str_]
    doppler_sat_id: NDArray[np.str_]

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
        pr_ok, d_ok = usable_rows(self.pr_corrected_m, self.pr_sigma_m, self.sat_p_ecef_m, self.doppler_hz,
                                  self.wavelength_m, self.doppler_sigma_mps, self.doppler_sat_p_ecef_m,
                                  self.sat_v_ecef_mps, self.sat_clk_drift_sps)
        if pr_ok.all() and d_ok.all():
            return self.checked_finite()
        pr_names = ("clock_system", "pr_corrected_m", "pr_sigma_m", "sat_p_ecef_m", "sat_id")
        return EpochObservations(**{
            f.name: getattr(self, f.name) if f.name == "spp_clk_m"
            else getattr(self, f.name)[pr_ok if f.name in pr_names else d_ok] for f in fields(self)})

    def checked_finite(self) -> "EpochObservations":
        """This epoch, known to have only rows :meth:`finite` keeps (checked by the caller, e.g.
        ``run_fgo`` for a whole log at once with :func:`usable_rows`): :meth:`finite` is then free."""
        object.__setattr__(self, "_checked_finite", True)  # a cache, not state: frozen otherwise
        return self


def usable_rows(pr_corrected_m, pr_sigma_m, sat_p_ecef_m, doppler_hz, wavelength_m, doppler_sigma_mps,
                doppler_sat_p_ecef_m, sat_v_ecef_mps, sat_clk_drift_sps) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(pseudorange rows, Doppler rows) whose every factor input is finite and whose sigma is
    positive: the rule of :meth:`EpochObservations.finite`, for any number of rows."""
    pr_ok = (np.isfinite(pr_corrected_m) & np.isfinite(pr_sigma_m) & (pr_sigma_m > 0)
             & np.isfinite(sat_p_ecef_m).all(axis=1))
    d_ok = (np.isfinite(doppler_hz) & np.isfinite(wavelength_m) & np.isfinite(doppler_sigma_mps)
            & (doppler_sigma_mps > 0) & np.isfinite(doppler_sat_p_ecef_m).all(axis=1)
            & np.isfinite(sat_v_ecef_mps).all(axis=1) & np.isfinite(sat_clk_drift_sps))
    return pr_ok, d_ok


# --------------------------------------------------------------------------- estimator

class _Pending:
    """Factors, values and epochs collected for the next smoother update, and the GNSS rows
    carried onto the current key state (``bucket``, turned into factors by
    :meth:`FgoEstimator._emit_bucket`). ``carried``: the carried epochs since the last update."""

    def __init__(self, anchor: KeyAnchor | None = None) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.states: list[tuple[int, EpochState, list[int]]] = []
        self.bucket: CarryBucket | None = CarryBucket(anchor) if anchor is not None else None
        self.carried: list[int] = []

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
        #: new states at most this often, s (0: every epoch); ``key_interval_s = None`` resolved (fgo.carry)
        self.key_interval_s = resolve_key_interval(config.smoother.key_interval_s, self.imu is not None,
                                                   self.lever_body_m)
        self._carry_from_t = math.inf  # epochs before this time get states of their own (SETTLE_S)
        self._gnss_t = -math.inf  # the last epoch with GNSS rows
        self.frame: EnuFrame | None = None
        self._ecef_T_nav: gtsam.Pose3 | None = None  # the frame as GTSAM's GNSS factors take it
        self._imu_params = None
        self._cv_params = cv_params(config.motion) if self.imu is None else None
        self._segment: _Segment | None = None
        self._k = -1
        self._last: EpochState | None = None
        #: (state A, preintegration from A, its end time): see predict()
        self._run: tuple[EpochState, gtsam.PreintegratedCombinedMeasurements, float] | None = None
        self._pending_odo = None
        self._pending_odo_t = None
        self._pending = _Pending()
        self._key_k = -1  # the newest key state (fgo.carry)
        self._system_order = np.array(systems)
        self._system_sorter = np.argsort(self._system_order)
        self._antenna_cache: tuple[EpochState | None, NDArray | None] = (None, None)
        self._last_update_t = -math.inf
        self._next_t: dict[float, float] = {}  # epoch time -> the next epoch's (prepare())
        self.online: dict[int, EpochState] = {}
        self.smoothed: dict[int, EpochState] = {}
        #: smoother epoch k -> marginal covariance (6, 6) of a pose (Pose3 tangent: rotation rad,
        #: translation m, body axes): the filtering covariance of the newest epoch of the update
        #: that estimated k (data up to that update; for the update's last epoch its own, the
        #: batch's other epochs share it), see :meth:`position_sd_enu_m` and docs/fgo.md
        self.pose_cov: dict[int, NDArray[np.float64]] = {}
        self.epoch_time: dict[int, float] = {}
        self.resets = 0
        self.clock_jumps = 0
        #: epochs that got states of their own (the others were carried onto them, fgo.carry)
        self.key_states = 0
        #: smoother epoch k -> why a segment began there (a str enum: compares equal to
        #: "start", "reset", "restart").
        self.segment_starts: dict[int, SegmentStart] = {}
        #: key epoch K -> the epochs carried onto it: (k, A, prediction), see fgo.carry
        self._carried_of: dict[int, list[tuple[int, EpochState, EpochState]]] = {}
        self._jump_t: float | None = None   # epoch time of the detected clock jump
        self._checked_t: float | None = None  # epoch time whose clock was checked for a jump
        self._all_segments: list[_Segment] = []

    def prepare(self, epoch_times_s: NDArray) -> None:
        """Precompute the IMU pieces between the given epoch times, and which epoch follows which
        (optional: a speed-up, and with key states the update moves to a key state's last epoch,
        see :meth:`_update_ends_bucket`)."""
        t = np.asarray(epoch_times_s, dtype=np.float64)
        if self.imu is not None:
            self._imu_grid = ImuGrid.build(self.imu.t_gps_s, self._imu_fw, t)
        if self.imu is not None and self.key_interval_s > 0:
            u = sorted_unique(t[np.isfinite(t)])
            self._next_t = dict(zip(u[:-1].tolist(), u[1:].tolist()))

    def _preintegrate(self, bias: gtsam.imuBias.ConstantBias, t0: float, t1: float):
        pim = gtsam.PreintegratedCombinedMeasurements(self._imu_params, bias)
        self._integrate(pim, t0, t1)
        return pim

    def _integrate(self, pim: gtsam.PreintegratedCombinedMeasurements, t0: float, t1: float) -> None:
        """The IMU over [t0, t1] into ``pim`` (added to what it holds)."""
        if self._imu_grid is None or not self._imu_grid.integrate(pim, t0, t1):
            preintegrate_imu(pim, self.imu.t_gps_s, self._imu_fw, t0, t1)

    def _start_run(self, base: EpochState) -> None:
        """Predictions (and the next IMU factor) integrate from ``base`` on (see :meth:`predict`)."""
        self._run = (base, gtsam.PreintegratedCombinedMeasurements(self._imu_params, base.bias), base.t_gps_s) \
            if self.imu is not None else None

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
              obs: EpochObservations, *, yaw_rad: float | None = None,
              velocity_sigma_mps: float | None = None, reason: SegmentStart = SegmentStart.START) -> EpochState:
        """First epoch: priors from a single-point fix (antenna ``p_ecef_m``, ``v_ecef_mps``,
        clocks ``clk_m`` (S,) and drift in metres) plus the epoch's pseudoranges.

        ``yaw_rad`` (heading of body x, ENU, counter-clockwise from east) defaults to the
        direction of ``v_ecef_mps`` when it is fast enough, else unknown (σ = π).
        ``velocity_sigma_mps`` overrides the velocity prior sigma (e.g. a velocity from
        position differences); the yaw prior then widens to match (σ_v / speed).
        ``reason`` is recorded in :attr:`segment_starts` (``RESTART`` after an outage).
        The first start fixes the navigation frame: ENU at ``p_ecef_m``.
        A smoother still running is closed first.
        """
        if self._segment is not None:
            self.stop()
        cfg = self.config
        if self.frame is None:
            self.frame = EnuFrame.from_ecef(p_ecef_m)
            self._ecef_T_nav = ecef_T_nav_pose(self.frame)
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
        return self._begin_checked(state, obs, yaw_sigma, v_sigma, clk_known, SegmentStart(reason))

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
                       clk_known: NDArray[np.bool_], reason: SegmentStart) -> EpochState:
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
        values.insert(j=keys.pose, pose3=state.pose)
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
            values.insert(j=keys.bias, constant_bias=bias)
            new_keys.append(keys.bias)
        else:
            graph.add(gtsam.PriorFactorConstantBias(ZERO_BIAS_KEY, gtsam.imuBias.ConstantBias(),
                                                    gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
            values.insert(ZERO_BIAS_KEY, gtsam.imuBias.ConstantBias())
            engine.persistent_keys.append(ZERO_BIAS_KEY)
            graph.add(level_factor(keys, cfg.level_sigma_rad))
        self.epoch_time[k] = state.t_gps_s
        self._key_k = k
        self.key_states += 1
        self._carry_from_t = state.t_gps_s + SETTLE_S
        if obs.pr_corrected_m.shape[0]:
            self._gnss_t = state.t_gps_s
        self._pending = _Pending(KeyAnchor(k, state))
        self._pending.add(k, state, graph, values, new_keys)
        self._carry(state, obs)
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
            # From the state the current chain of carried epochs started from (the last key
            # state, or its update): one preintegration from there, extended epoch by epoch,
            # which is also the IMU factor of the next key state.
            base, pim, t_end = self._run if self._run is not None else (None, None, None)
            if base is None or t_gps_s < t_end:
                base = last
                pim = self._preintegrate(last.bias, last.t_gps_s, t_gps_s)
            elif t_gps_s > t_end:
                self._integrate(pim, t_end, t_gps_s)
            self._run = (base, pim, t_gps_s)
            nav = pim.predict(gtsam.NavState(base.pose, base.v_nav_mps), base.bias)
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

    def antennas_ecef(self, states: list[EpochState]) -> tuple[NDArray, NDArray, NDArray]:
        """:meth:`antenna_ecef` of many states at once: antenna positions (N, 3), antenna
        velocities (N, 3, the body's, as there) and body positions (N, 3), ECEF, m and m/s."""
        R = np.array([s.pose.rotation().matrix() for s in states])
        t = np.array([s.pose.translation() for s in states])
        v = np.array([s.v_nav_mps for s in states], dtype=np.float64)
        # each row as antenna_ecef computes it, (1, 3) @ (3, 3): an (N, 3) @ (3, 3) product
        # rounds differently in the last bit
        A = self.frame.R_ecef_nav.T
        p_nav = t + R @ self.lever_body_m

        def rows(x):
            return np.matmul(x[:, None, :], A)[:, 0, :]
        return rows(p_nav) + self.frame.origin_ecef_m, rows(v), rows(t) + self.frame.origin_ecef_m

    def position_sd_enu_m(self, states: list[EpochState], pose_cov: NDArray) -> NDArray[np.float64]:
        """Standard deviations (N, 3) of the antenna positions of ``states``, east/north/up of the
        local ENU frame at each antenna (m), from their pose covariances ``pose_cov`` (N, 6, 6)
        (Pose3 tangent: δθ, δt in body axes; :attr:`pose_cov`).

        The antenna is p = t + R·l (lever l, body): to first order δp_nav = R·δt − R·[l]×·δθ, so
        Σ_nav = J Σ Jᵀ with J = [−R[l]×, R]; then rotated from the navigation frame (ENU at the
        origin) to the ENU axes at the antenna (they differ by ~0.01° per km from the origin)."""
        n = len(states)
        if n == 0:
            return np.zeros((0, 3))
        R = np.array([s.pose.rotation().matrix() for s in states])           # (N, 3, 3) nav <- body
        t = np.array([s.pose.translation() for s in states])
        lx, ly, lz = self.lever_body_m
        skew = np.array([[0.0, -lz, ly], [lz, 0.0, -lx], [-ly, lx, 0.0]])
        J = np.concatenate([-R @ skew, R], axis=2)                            # (N, 3, 6)
        cov_nav = J @ np.asarray(pose_cov) @ np.transpose(J, (0, 2, 1))      # (N, 3, 3)
        p_ecef = self.frame.to_ecef(t + R @ self.lever_body_m)
        lat, lon, _h = pymap3d.ecef2geodetic(p_ecef[:, 0], p_ecef[:, 1], p_ecef[:, 2], deg=False)
        lat, lon = (np.broadcast_to(np.asarray(a, dtype=np.float64), (n,)) for a in (lat, lon))  # scalars for n = 1
        R_ecef_enu = r_ecef_enu(np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon))  # (N, 3, 3) ENU -> ECEF
        A = np.transpose(R_ecef_enu, (0, 2, 1)) @ self.frame.R_ecef_nav        # local ENU <- nav
        cov_enu = A @ cov_nav @ np.transpose(A, (0, 2, 1))
        var = np.diagonal(cov_enu, axis1=1, axis2=2)
        return np.sqrt(np.where(var >= 0, var, np.nan))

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
                                       clk_known, SegmentStart.RESET)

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
        offset = np.asarray(spp_clk_m, dtype=np.float64) / C - pred.clk_s  # NaN without a fix (no warning)
        known = np.isfinite(offset)
        clock_system = np.asarray(clock_system)
        if clock_system.size and not known.all():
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
        if not known.any():
            return pred
        worst = float(np.abs(offset).max()) if known.all() else float(np.max(np.abs(offset[known])))
        if worst <= self.config.clock.jump_threshold_s:
            return pred
        if spp_p_ecef_m is not None and np.all(np.isfinite(spp_p_ecef_m)):
            moved_m = float(np.linalg.norm(np.asarray(spp_p_ecef_m) - self.antenna_ecef(pred)[0]))
            if moved_m > 0.1 * C * worst:
                return pred
        offset = np.where(known, offset, float(np.median(offset[known])))
        self.clock_jumps += 1
        self._jump_t = t
        logger.info("receiver clock jump at t = %.3f (%.3g s)", t, float(np.max(np.abs(offset))))
        return EpochState(t, pred.pose, pred.v_nav_mps, pred.bias, pred.clk_s + offset, pred.drift_sps)

    def flush(self) -> None:
        """Run the smoother on epochs collected since the last update (if any)."""
        if self._segment is not None and (self._pending.states or self._pending.bucket or self._pending.carried):
            self._flush()

    def _flush(self) -> EpochState:
        seg, pend = self._segment, self._pending
        eng = seg.engine
        self._emit_bucket()
        with_bias = self.imu is not None
        if pend.states:
            k_last, st_last, _keys = pend.states[-1]
        else:  # only factors carried onto the key state (at a stop or the end)
            k_last, st_last = pend.bucket.anchor.k, pend.bucket.anchor.state
        t_last = max(st_last.t_gps_s, self.epoch_time[pend.carried[-1]]) if pend.carried else st_last.t_gps_s
        self._freeze(eng, eng.dropped_by_update(t_last), with_bias)
        eng.update([(k, st.t_gps_s, keys) for k, st, keys in pend.states], pend.graph, pend.values, touched=k_last)
        # Online estimate: what the system knows at each epoch's time. Epochs inside an update
        # batch (and carried epochs) only had their prediction then; the batch's last epoch has
        # the update.
        for k, st, _keys in pend.states[:-1]:
            self.online[k] = st
        est = eng.state(EpochKeys(k_last), st_last.t_gps_s, with_bias)
        if pend.states:
            self.online[k_last] = est
        if self.config.position_covariance:
            # The newest epoch sits in the Bayes tree's root clique: its marginal is cheap (~1 ms
            # per update), while the oldest epoch's, as it leaves the window, costs ~40 ms (ISAM2
            # rebuilds the separator marginals from the root down after every update).
            cov = eng.pose_covariance(EpochKeys(k_last))
            if cov is not None:
                for k, _st, _keys in pend.states:
                    self.pose_cov[k] = cov
                for k in pend.carried:
                    self.pose_cov[k] = cov
        leaving = eng.leaving(t_last)
        self._freeze(eng, leaving, with_bias)
        eng.marginalize(leaving)
        self._last = est
        self._start_run(est)
        self._last_update_t = t_last
        # Later epochs are predicted from the update's estimate: carried onto it from there.
        self._pending = _Pending(KeyAnchor(k_last, est))
        return est

    def _freeze(self, eng: FixedLagEngine, ks: list[int], with_bias: bool) -> None:
        """The final fixed-lag estimates of epochs ``ks``, read just before they leave the window
        (and of the epochs carried onto them)."""
        keep = self.config.smoother.solver is SolverKind.BATCH  # finish() carries them again
        for k in ks:
            est = self.smoothed[k] = eng.state(EpochKeys(k), self.epoch_time[k], with_bias)
            carried = self._carried_of.get(k, ()) if keep else self._carried_of.pop(k, ())
            self.smoothed.update(self._carried_estimates(est, carried))

    def _carried_estimates(self, est: EpochState, carried) -> list[tuple[int, EpochState]]:
        """The estimates of epochs carried onto a key state with estimate ``est``: the IMU's
        motion from it (:func:`fgo.carry.carry_state`)."""
        if not carried:
            return []
        g = self._imu_params.n_gravity if self.imu is not None else None
        states = carry_states(est, [(anchor, pred) for _kc, anchor, pred in carried], g)
        return [(kc, st) for (kc, _a, _p), st in zip(carried, states)]

    def _step(self, pred: EpochState, obs: EpochObservations) -> EpochState:
        cfg = self.config
        last = self._last
        t = pred.t_gps_s
        if t - last.t_gps_s <= 0:
            raise FgoError(f"epoch times must increase (t = {t:.3f} after {last.t_gps_s:.3f})")
        # Receiver clock jump (see check_clock_jump): clocks re-initialised, continuity dropped.
        if self._checked_t != t:
            pred = self.check_clock_jump(pred, obs.clock_system, obs.pr_corrected_m, obs.sat_p_ecef_m, obs.spp_clk_m)
        jump = self._jump_t == t
        anchor = self._pending.bucket.anchor
        key_k = self._key_k  # the last key state (its time: self.epoch_time)
        t_key = self.epoch_time[key_k]
        self._k += 1
        k = self._k
        self.epoch_time[k] = t
        if obs.pr_corrected_m.shape[0]:
            if t - self._gnss_t > 1.0 + 1e-6:  # GNSS back after a gap: settle before carrying again
                self._carry_from_t = t + SETTLE_S
            self._gnss_t = t
        if (self.imu is not None and not jump and t - t_key < self.key_interval_s - 1e-6
                and t >= self._carry_from_t - 1e-6):
            # Between key states: the epoch is carried onto the last one (fgo.carry).
            self._carry(pred, obs)
            self._pending.carried.append(k)
            self._carried_of.setdefault(key_k, []).append((k, anchor.state, pred))
            self.online[k] = pred
            self._last = pred
            if self._update_ends_bucket(t, t_key):
                est = self._flush()
                # this epoch's online estimate: carried from the update's estimate of its key state
                self.online[k] = carry_state(est, anchor.state, pred, self._imu_params.n_gravity)
                return self.online[k]
            return pred
        # The motion since the key state: from its time, reusing the prediction's
        # preintegration when the previous epoch was the key state itself.
        from_key = last.t_gps_s == t_key
        last = anchor.state if not from_key else last
        prev = EpochKeys(key_k)
        keys = EpochKeys(k)
        dt = t - t_key
        self._emit_bucket()
        self._key_k = k
        self.key_states += 1

        # Doubles go in by keyword: pybind then rejects the ~45 other overloads of insert
        # by name, 3x faster than by trying to convert the value to each type.
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(j=keys.pose, pose3=pred.pose)  # by keyword, as the doubles: 31 -> 19 us
        values.insert(keys.velocity, pred.v_nav_mps)
        values.insert(j=keys.drift, c=float(pred.drift_sps))
        for j, s in enumerate(self.systems):
            values.insert(j=keys.clock(s), c=float(pred.clk_s[j]))
        new_keys = [keys.pose, keys.velocity, keys.drift, *keys.clocks(self.systems)]
        if self.imu is not None:
            base, pim, t_pim = self._run if self._run is not None else (None, None, None)
            if base is not last or t_pim != t:
                pim = self._preintegrate(last.bias, t_key, t)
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
        if self.odometry is not None and self._odometry_covers(t_key, t):
            graph.add(odometry_factor(prev, keys, self.odometry, t_key, t, cfg.motion,
                                      increment=self._pending_odo if (self._pending_odo_t == t and from_key) else None))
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
        self._start_run(pred)
        self._pending.add(k, pred, graph, values, new_keys)
        self._pending.bucket = CarryBucket(KeyAnchor(k, pred))
        self._carry(pred, obs)
        if t - self._last_update_t >= cfg.smoother.update_every_s - 1e-9:
            return self._flush()
        self._last = pred
        return pred

    def _update_ends_bucket(self, t: float, t_key: float) -> bool:
        """Update now, at the carried epoch ``t``, when the next epoch (prepare()) will be a new key
        state that the update would be due at. The key state ``t_key``'s rows then go in as one
        merged factor per signal; an update at the next key state itself would hold its own
        epoch's rows alone and add the carried epochs after it as a second factor per signal
        (1.5 factors per signal and key state instead of 1; docs/fgo.md, "Key states")."""
        t_next = self._next_t.get(t)
        return (t_next is not None and t_next - t_key >= self.key_interval_s - 1e-6
                and t_next - self._last_update_t >= self.config.smoother.update_every_s - 1e-9)

    def _carry(self, pred: EpochState, obs: EpochObservations) -> None:
        """The epoch's GNSS rows into the current key state's bucket (fgo.carry): as they are
        for the key state's own epoch, else moved onto it by the prediction ``pred``."""
        cached_state, cached_p = self._antenna_cache
        p_ant = cached_p if cached_state is pred else self.antenna_ecef(pred)[0]
        use_d = self.config.use_doppler and obs.doppler_hz.shape[0] > 0
        omega = self._omega_body(pred) if use_d else np.zeros(3)
        clock_index = None
        if obs.clock_system.shape[0]:
            clock_index = self._system_sorter[np.searchsorted(self._system_order, obs.clock_system,
                                                              sorter=self._system_sorter)]
        self._pending.bucket.add(carried_rows(
            self._pending.bucket.anchor.state, pred, obs, clock_index=clock_index, antenna_ecef_m=p_ant,
            omega_body_radps=omega, lever_body_m=self.lever_body_m, R_ecef_nav=self.frame.R_ecef_nav,
            use_doppler=use_d, gravity_nav_mps2=self._imu_params.n_gravity if self.imu is not None else None))

    def _emit_bucket(self) -> None:
        """The factors of the rows carried onto the current key state (merged per signal)."""
        bucket = self._pending.bucket
        if not bucket:
            return
        self._pending.bucket = CarryBucket(bucket.anchor)
        cfg = self.config
        keys = EpochKeys(bucket.anchor.k)
        pr, dop = bucket.merged(self.frame.R_ecef_nav, self.lever_body_m)
        graph = self._pending.graph
        if pr.pr_m.shape[0]:
            cur = {s: keys.clock(s) for s in self.systems}
            add_pseudorange_factors(graph, keys.pose, [cur[s] for s in pr.clock_system.tolist()], pr.pr_m,
                                    pr.sat_p_ecef_m, pr.sigma_m, pr.lever_body_m, self._ecef_T_nav, cfg.obs)
        if dop.doppler_hz.shape[0]:
            add_doppler_factors(graph, keys, dop.doppler_hz, dop.wavelength_m, dop.sat_p_ecef_m, dop.sat_v_ecef_mps,
                                dop.sat_clk_drift_sps, dop.rx_nominal_ecef_m, self.lever_body_m, dop.omega_body_radps,
                                dop.sigma_mps, self._ecef_T_nav, cfg.obs)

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
                    self._freeze(seg.engine, [k], self.imu is not None)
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
                out.update(self._carried_estimates(out[k], self._carried_of.get(k, ())))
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
