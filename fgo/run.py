"""One run of the smoother over a log with a gate: geometry, gating, smoothing, results.

:func:`run_fgo` is the library call (log in memory -> :class:`RunResult`); the command line
(:mod:`fgo.cli`) reads the log, calls it and writes the files (:func:`write_outputs`).

Pipeline per log:

1. the epoch stream (:func:`epochs.stream.epoch_stream`): single-point solution of every epoch
   (satellite states, elevation/azimuth, corrected pseudoranges, LS residuals, first fix,
   velocity and clock), candidates, noise, labels, the gate's epochs;
2. per epoch (in time order): the gate sees the candidate observations (one primary signal
   per satellite with a valid ephemeris), a window of past epochs and the smoother's
   prediction, and decides; the kept observations become factors; the smoother updates;
3. at the end the smoothed (or batch) trajectory, per-observation decisions and post-fit
   residuals, and timing.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from epochs.ahead import StreamAhead, ahead_enabled
from epochs.stream import EpochStream, StreamConfig, epoch_stream
from fgo.carry import declares_lever_arm
from fgo.noise import Weighting
from fgo.config import FgoConfig, SolverKind
from fgo.engines import EpochState
from fgo.smoother import EpochObservations, FgoEstimator, usable_rows
from gate.base import GateEpoch, ObservationGate, PredictedState, PredictionSource, check_decision
from gnss_io.corrections import geometric_range_m
from plumbing.errors import InputError
from gnss_io.spp import SppConfig, SppSolution
from gnss_io.types import SPEED_OF_LIGHT_MPS, GnssLog

__all__ = ["RunResult", "run_fgo", "check_log", "TrajectorySource", "EPOCH_STATUS", "SKIP_REASONS"]

logger = logging.getLogger(__name__)

C = SPEED_OF_LIGHT_MPS


class TrajectorySource(Enum):
    """What an epoch's row of the output trajectory comes from (``RunResult.source`` holds the
    values): the smoother, the single-point fix (before the smoother started), or nothing."""

    FGO = "fgo"
    SPP = "spp"
    NONE = "none"


#: Per-epoch ``status`` of the output trajectory (docs/fgo.md, "Hard data"):
#: fgo — smoother state of an epoch that added GNSS factors; predicted — smoother state of an
#: epoch without any (no usable satellite, or all excluded): carried by the motion model
#: (and smoothed by its neighbours); reset — the smoother restarted here from the prediction
#: after a GTSAM failure; restart — restarted here from the single-point fix after an outage
#: longer than ``FgoConfig.max_prediction_s``; spp — single-point fix (smoother not running);
#: duplicate — same time as the previous epoch: a copy of that epoch's row; none — no estimate.
EPOCH_STATUS = ("fgo", "predicted", "reset", "restart", "spp", "duplicate", "none")
#: Why an epoch has no smoother state (``RunResult.skip_reason``; "" when it has one).
SKIP_REASONS = ("duplicate_time", "time_not_increasing", "no_satellites", "no_fix", "waiting_for_motion")

# A typical single-point horizontal error in towns, m: the noise of velocities from position
# differences when the log has no Doppler (used only to start the smoother with an IMU).
_SPP_POSITION_SIGMA_M = 5.0
_FD_BASELINE_S = 5.0


@dataclass(frozen=True)
class RunResult:
    """Outcome of :func:`run_fgo`.

    Per epoch ``(E,)`` (all epochs of the log): ``t_gps_s``; ``source`` (the values of
    :class:`TrajectorySource`: "fgo", "spp" before the smoother started, "none" without any
    fix); ``p_ecef_m`` (E, 3) final antenna position (smoothed, or batch); ``p_body_ecef_m`` (E, 3) the body origin (IMU) of the same states
    (equal to the antenna for single-point rows); ``p_online_ecef_m`` / ``p_online_body_ecef_m``
    (E, 3) what was known at the epoch's own time (its update, or its prediction inside an
    update batch, see ``SmootherConfig.update_every_s``); ``v_ecef_mps`` (E, 3); ``clk_m`` (E, S) receiver clock per constellation
    ``systems`` (m); ``drift_mps`` (E,); ``n_candidates`` / ``n_kept`` (E,).

    Per candidate observation ``(M,)``: ``obs_row`` (row in the log's ObservationTable),
    ``obs_epoch`` (epoch index), ``keep``, ``p_nlos``, ``sigma_pred_m`` (NaN where the gate
    gave none), ``el_rad``, ``az_rad``, ``pr_sigma_m`` (the sigma used), ``residual_m``
    (pseudorange residual w.r.t. the final trajectory, m).

    ``status`` (E,): see :data:`EPOCH_STATUS`; ``skip_reason`` (E,): see :data:`SKIP_REASONS`
    ("" for epochs with a smoother state); ``resets``: GTSAM failures recovered by a restart
    from the prediction; ``restarts``: restarts from a fix after an outage;
    ``restarts_diverged``: restarts from a fix after the smoother stayed far from every fix
    (``FgoConfig.divergence_restart_m``); ``clock_jumps``; ``key_interval_s``: the key
    interval the run used (``SmootherConfig.key_interval_s`` resolved, fgo.carry) and
    ``key_states``: smoother epochs with states of their own (the others were carried).

    ``p_sd_enu_m`` (E, 3): standard deviation of the final antenna position, east/north/up
    in the local frame of each epoch (m), from the smoother's marginal covariance: the
    filtering covariance of the newest epoch of the update that estimated the epoch (data up
    to it; an upper bound of the smoothed state's, docs/fgo.md "Position covariance"); NaN
    where none was computed (single-point rows, no smoother update, ``--solver batch``), None
    when the run computed none (``FgoConfig.position_covariance`` false).

    ``wall_s``: processing time (single-point solution + gating + smoothing, not reading or
    writing files); ``timings_s`` splits it (``spp_s``, ``gate_s``) and gives the process CPU
    time ``cpu_s`` (a fairer figure on a machine shared with other jobs). ``origin_ecef_m``: navigation-frame origin (NaN if never started).
    """

    gate: str
    t_gps_s: NDArray[np.float64]
    source: NDArray[np.str_]
    p_ecef_m: NDArray[np.float64]
    p_body_ecef_m: NDArray[np.float64]
    p_online_ecef_m: NDArray[np.float64]
    p_online_body_ecef_m: NDArray[np.float64]
    v_ecef_mps: NDArray[np.float64]
    clk_m: NDArray[np.float64]
    drift_mps: NDArray[np.float64]
    systems: tuple[str, ...]
    n_candidates: NDArray[np.int64]
    n_kept: NDArray[np.int64]
    obs_row: NDArray[np.int64]
    obs_epoch: NDArray[np.int64]
    keep: NDArray[np.bool_]
    p_nlos: NDArray[np.float64]
    sigma_pred_m: NDArray[np.float64]
    el_rad: NDArray[np.float64]
    az_rad: NDArray[np.float64]
    pr_sigma_m: NDArray[np.float64]
    residual_m: NDArray[np.float64]
    ls_residual_m: NDArray[np.float64]
    wall_s: float
    resets: int
    clock_jumps: int
    origin_ecef_m: NDArray[np.float64]
    timings_s: dict[str, float] = field(default_factory=dict)
    status: NDArray[np.str_] | None = None
    skip_reason: NDArray[np.str_] | None = None
    restarts: int = 0
    restarts_diverged: int = 0
    p_sd_enu_m: NDArray[np.float64] | None = None
    key_interval_s: float = 0.0
    key_states: int = 0

    @property
    def n_epochs(self) -> int:
        return int(self.t_gps_s.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.t_gps_s[-1] - self.t_gps_s[0]) if self.n_epochs > 1 else 0.0


def check_log(log: GnssLog, gate: ObservationGate, *, path: str = "log") -> None:
    """Refuse logs the run cannot use, with one clear message (InputError)."""
    if log.obs.n_epochs == 0 or log.obs.n_obs == 0:
        raise InputError(f"{path}: no GNSS observations")
    if not log.ephemerides and log.precise_orbits is None:
        raise InputError(f"{path}: no satellite orbits (topics /gnss/ephemeris and /gnss/precise_orbit are empty)")
    if gate.needs_labels and (log.labels is None or len(log.labels) == 0):
        raise InputError(f"{path}: gate {gate.name!r} needs NLOS labels but the log has no /labels/nlos")


def _spp_prediction(sol: SppSolution, i: int) -> PredictedState:
    t = float(sol.t_gps_s[i])
    if not sol.solved[i]:
        return PredictedState.unknown(t, sol.systems)
    return PredictedState(t, PredictionSource.SPP, sol.p_ecef_m[i], sol.v_ecef_mps[i], sol.systems, sol.clk_m[i],
                          clk_drift_mps=float(sol.clk_drift_mps[i]))


def run_fgo(log: GnssLog, gate: ObservationGate, config: FgoConfig = FgoConfig(), *,
            spp_config: SppConfig | None = None, progress: Callable[[int, int], None] | None = None,
            path: str = "log") -> RunResult:
    """Run gate + smoother over every epoch of ``log``.

    Parameters
    ----------
    log : the log (observations, ephemerides; IMU / odometry / labels when present).
    gate : the observation gate.
    config : smoother and model settings.
    spp_config : settings of the single-point solution (defaults: SPP defaults with the
        smoother's elevation mask).
    progress : called as ``progress(done, total)`` every few epochs.

    On more than one core, a run of 3,000-20,000 epochs behind a gate without a ``prepare`` hook
    computes the later part of its epoch stream in a worker process (:mod:`epochs.ahead`: the
    same numbers); ``FGO_GATE_PREFETCH=0`` keeps it in this process.
    """
    check_log(log, gate, path=path)
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    obs = log.obs
    n_ep = obs.n_epochs
    stream_config = StreamConfig(elevation_mask_deg=config.obs.elevation_mask_deg, pr_noise=config.obs.pr_rule,
                                 doppler_noise=config.obs.doppler_rule)
    prepare = getattr(gate, "prepare", None)
    # A gate that reads the whole stream first (prepare) gets it whole; the others start on its
    # first part while a worker computes the rest (epochs.ahead; the same numbers either way).
    ahead = None
    if not callable(prepare) and ahead_enabled(n_ep):
        ahead = StreamAhead(log, stream_config, spp_config=spp_config, name=path)
        stream = ahead.head
        if stream.row.size == 0:  # nothing to start on: all of it now (and its checks)
            stream = ahead.whole()
    else:
        stream = epoch_stream(log, stream_config, spp_config=spp_config, name=path)
    try:
        return _run(log, gate, config, stream, ahead, t_start, cpu_start, progress, path)
    finally:
        if ahead is not None:
            ahead.close()


def _check_stream(obs, sol: SppSolution, n_candidates: int, path: str) -> None:
    """InputError when no observation has a usable orbit; a warning naming satellites without one."""
    if n_candidates == 0:
        missing = sorted(set(obs.sat_id[~sol.sat_valid].tolist()))
        raise InputError(f"{path}: no observation has a usable ephemeris (satellites without one: "
                         f"{', '.join(missing[:12])}{' ...' if len(missing) > 12 else ''})")
    no_eph = sorted(set(obs.sat_id[~sol.sat_valid & np.isin(obs.system, ("G", "R", "E", "C", "J"))].tolist()))
    if no_eph:
        logger.warning("%s: no ephemeris for %d satellites, their observations are skipped: %s", path, len(no_eph),
                       ", ".join(no_eph[:20]))


def _run(log: GnssLog, gate: ObservationGate, config: FgoConfig, stream: EpochStream, ahead: StreamAhead | None,
         t_start: float, cpu_start: float, progress, path: str) -> RunResult:
    """run_fgo's loop over the epochs of ``stream`` (with ``ahead``: its first part, longer
    from epoch ``ahead.split`` on, :meth:`epochs.ahead.StreamAhead.extend`)."""
    obs = log.obs
    sol = stream.sol
    t_spp = time.perf_counter() - t_start
    split = ahead.split if ahead is not None and stream is ahead.head else obs.n_epochs
    if split == obs.n_epochs:
        _check_stream(obs, sol, stream.row.size, path)
    systems = sol.systems
    lever = np.asarray(log.info.mounting.lever_body_m) if log.info.mounting is not None else np.zeros(3)
    est = FgoEstimator(config, systems, imu=log.imu, odometry=log.odometry, lever_body_m=lever)
    if est.key_interval_s > 0 and est.imu is not None and not declares_lever_arm(lever):
        # carried epochs take the IMU's motion as exact, antenna offset included; only when asked
        # for: "auto" carries nothing without a lever arm (docs/fgo.md, "Key states")
        logger.warning("%s: key states (--key-interval) with no lever arm declared: they assume the antenna "
                       "sits at the IMU and lose precision when it does not (docs/fgo.md, 'Key states')", path)
    est.prepare(obs.epoch_t_gps_s)

    n_ep, m = obs.n_epochs, stream.row.size
    keep_all = np.zeros(m, dtype=bool)
    p_nlos = np.full(m, np.nan)
    sigma_pred = np.full(m, np.nan)
    sigma_used = stream.pr_sigma_m.copy()
    el_all = stream.el_rad.copy()
    az_all = stream.az_rad.copy()
    pr_corr_all = stream.pr_corrected_m.copy()
    clean = _clean_epochs(stream, sigma_used)
    k_of_epoch = np.full(n_ep, -1, dtype=np.int64)
    window: deque[GateEpoch] = deque()
    window_s = float(getattr(gate, "window_s", 0.0) or 0.0)
    static_since: float | None = None
    tg = time.perf_counter()
    prepare = getattr(gate, "prepare", None)
    if callable(prepare):  # optional gate hook: the whole stream before the first epoch
        prepare(stream)
    gate_s = time.perf_counter() - tg
    wait_s = 0.0  # time spent waiting for the rest of the stream (epochs.ahead)
    progress_every = max(n_ep // 200, 1)
    skip_reason = np.full(n_ep, "", dtype="<U20")
    copy_of = np.full(n_ep, -1, dtype=np.int64)  # duplicated epoch -> the epoch it repeats
    n_factors = np.zeros(n_ep, dtype=np.int64)   # GNSS factors each epoch added
    v_fd, v_fd_sigma = _difference_velocity(sol)
    t_prev, i_prev = -math.inf, -1
    t_gnss = -math.inf  # last epoch that gave the smoother a GNSS factor
    restart_yaw: float | None = None  # heading to restart with after an outage
    restarts = 0
    restarts_diverged = 0
    far_since: float | None = None  # first epoch of the current run of predictions far from the fix

    for i in range(n_ep):
        if i == split:  # the next part of the stream, from the worker: the same arrays, longer
            tw = time.perf_counter()
            stream = ahead.extend()
            wait_s += time.perf_counter() - tw
            split = ahead.split
            sol = stream.sol
            if split == n_ep:
                _check_stream(obs, sol, stream.row.size, path)
            m0, m = keep_all.shape[0], stream.row.size
            keep_all = np.concatenate([keep_all, np.zeros(m - m0, dtype=bool)])
            p_nlos, sigma_pred = (np.concatenate([a, np.full(m - m0, np.nan)]) for a in (p_nlos, sigma_pred))
            sigma_used, el_all, az_all, pr_corr_all = (
                np.concatenate([a, b[m0:]]) for a, b in ((sigma_used, stream.pr_sigma_m), (el_all, stream.el_rad),
                                                         (az_all, stream.az_rad), (pr_corr_all, stream.pr_corrected_m)))
            v_fd, v_fd_sigma = _difference_velocity(sol)
            clean = _clean_epochs(stream, sigma_used)
        t = float(obs.epoch_t_gps_s[i])
        if not stream.epoch_new_time[i]:
            # Same time twice (or going back): the state at that time is already estimated.
            skip_reason[i] = "duplicate_time" if t == t_prev else "time_not_increasing"
            copy_of[i] = i_prev if t == t_prev else -1
            if progress is not None and (i % progress_every == 0 or i == n_ep - 1):
                progress(i + 1, n_ep)
            continue
        t_prev, i_prev = t, i
        ge, sl = stream.gate_epoch(i), stream.slice(i)
        if est.started and t - t_gnss > config.max_prediction_s:
            logger.info("no GNSS factor for %.1f s at t = %.3f: the smoother restarts at the next fix", t - t_gnss, t)
            restart_yaw = est.yaw_rad
            est.stop()
        if est.started:
            pred_state = est.predict(t)
            predicted = est.predicted_state(pred_state)
            if sol.solved[i]:
                d_nav = est.frame.to_nav(predicted.p_ecef_m) - est.frame.to_nav(sol.p_ecef_m[i])
                d_h = math.hypot(d_nav[0], d_nav[1])
                far_since = (far_since if far_since is not None else t) if d_h > config.divergence_restart_m else None
                if far_since is not None and t - far_since >= config.divergence_restart_s:
                    logger.warning("the smoother stayed > %.0f m from the single-point fixes for %.0f s; restarting "
                                   "it from the fix at t = %.3f", config.divergence_restart_m, t - far_since, t)
                    restart_yaw, far_since = est.yaw_rad, None
                    restarts_diverged += 1
                    est.stop()
        if not est.started:
            pred_state = None
            predicted = _spp_prediction(sol, i)
        as_streamed = bool(clean[i])  # the epoch's rows are the stream's, all usable (until changed below)
        if not sol.solved[i] and predicted.known and len(ge):
            as_streamed = False
            ge = stream.at_position(ge, predicted.p_ecef_m)
            mask = ge.el_rad >= np.deg2rad(config.obs.elevation_mask_deg)
            el_all[sl], az_all[sl], pr_corr_all[sl] = ge.el_rad, ge.az_rad, ge.pr_corrected_m
            sigma_used[sl] = ge.pr_sigma_m
        else:
            mask = np.ones(len(ge), dtype=bool)
        if pred_state is not None:
            # Before the gate: a receiver clock jump would make every satellite look wrong.
            jumped = est.check_clock_jump(pred_state, ge.clock_system, ge.pr_corrected_m, ge.sat_p_ecef_m,
                                          _spp_clock_m(sol, i), sol.p_ecef_m[i] if sol.solved[i] else None)
            if jumped is not pred_state:
                pred_state, predicted = jumped, est.predicted_state(jumped)
        tg = time.perf_counter()
        decision = check_decision(gate.decide(ge, tuple(window), predicted), len(ge), gate.name)
        gate_s += time.perf_counter() - tg
        keep = np.asarray(decision.keep, dtype=bool) & mask
        keep_all[sl] = keep
        if decision.p_nlos is not None:
            p_nlos[sl] = decision.p_nlos
        if decision.sigma_m is not None:
            sigma_pred[sl] = decision.sigma_m
            if config.obs.weighting is Weighting.PREDICTED:
                as_streamed = False
                s = np.asarray(decision.sigma_m, dtype=np.float64)
                sigma_used[sl] = np.where(np.isfinite(s), np.maximum(s, config.obs.min_sigma_m), sigma_used[sl])
        if decision.extra_sigma_m is not None:  # de-weighting: the predicted error in quadrature
            as_streamed = False
            extra = np.asarray(decision.extra_sigma_m, dtype=np.float64)
            sigma_used[sl] = np.where(np.isfinite(extra), np.hypot(sigma_used[sl], extra), sigma_used[sl])
        if window_s > 0:
            window.append(ge)  # the window keeps the epoch as observed: the gate's inputs never see its own bias
            while window and window[0].t_gps_s < t - window_s:
                window.popleft()
        if decision.bias_m is not None:  # the predicted bias out of the pseudoranges the factors use
            as_streamed = False
            bias = np.asarray(decision.bias_m, dtype=np.float64)
            ge = replace(ge, pr_corrected_m=ge.pr_corrected_m - np.where(np.isfinite(bias), bias, 0.0))
            pr_corr_all[sl] = ge.pr_corrected_m

        epoch_obs = _epoch_observations(ge, keep, mask, sigma_used[sl], stream, sl, sol, i, config, as_streamed)
        epoch_obs = epoch_obs.finite()
        n_factors[i] = epoch_obs.pr_corrected_m.shape[0] + (epoch_obs.doppler_hz.shape[0] if config.use_doppler else 0)
        if not est.started:  # the velocity a start needs (a running smoother is not stopped by a step)
            v_i, v_sigma = _start_velocity(sol, v_fd, v_fd_sigma, i)
        if est.started:
            est.step(pred_state, epoch_obs)
            k_of_epoch[i] = est.last_k
            if n_factors[i]:
                t_gnss = t
        elif sol.solved[i] and (restart_yaw is not None or _ready(est, v_i, v_sigma, t, config, static_since)):
            moving = np.all(np.isfinite(v_i)) and float(np.linalg.norm(v_i)) >= max(config.align_speed_mps, 2 * v_sigma)
            yaw = None if (moving or restart_yaw is None) else restart_yaw
            est.start(t, sol.p_ecef_m[i], v_i, sol.clk_m[i], float(sol.clk_drift_mps[i]), epoch_obs, yaw_rad=yaw,
                      velocity_sigma_mps=v_sigma if v_sigma > 0 else None,
                      reason="start" if restart_yaw is None else "restart")
            restarts += restart_yaw is not None
            restart_yaw = None
            k_of_epoch[i] = est.last_k
            t_gnss = t
        elif len(ge) == 0:
            skip_reason[i] = "no_satellites"
        elif not sol.solved[i]:
            skip_reason[i] = "no_fix"
        else:
            skip_reason[i] = "waiting_for_motion"
        if not est.started and sol.solved[i]:
            speed = float(np.linalg.norm(v_i)) if np.all(np.isfinite(v_i)) else np.inf
            if speed < max(config.align_speed_mps, 2 * v_sigma):
                static_since = t if static_since is None else static_since
            else:
                static_since = None
        if progress is not None and (i % progress_every == 0 or i == n_ep - 1):
            progress(i + 1, n_ep)

    final = est.finish()
    wall_s = time.perf_counter() - t_start
    timings = {"spp_s": t_spp + wait_s, "gate_s": gate_s, "cpu_s": time.process_time() - cpu_start}
    result = _assemble(gate, obs, sol, stream, est, final, k_of_epoch, keep_all, p_nlos, sigma_pred, sigma_used,
                       el_all, az_all, pr_corr_all, wall_s, timings)
    return _with_status(result, est, k_of_epoch, n_factors, skip_reason, copy_of, restarts - restarts_diverged,
                        restarts_diverged)


def _spp_clock_m(sol: SppSolution, i: int) -> NDArray[np.float64]:
    """The epoch's single-point clocks (S,) m, NaN without a fix: an unsolved epoch's
    ``clk_m`` holds zeros, which against a u-blox clock (up to ±0.5 ms) would look like a
    clock jump at every epoch without a fix."""
    return sol.clk_m[i] if sol.solved[i] else np.full(sol.clk_m.shape[1], np.nan)


def _difference_velocity(sol: SppSolution) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Velocity (E, 3) ECEF m/s from single-point positions ~``_FD_BASELINE_S`` apart, and its
    sigma (E,) m/s (√2·σ_p / Δt); NaN where no earlier fix lies 5-10 s back. Only for logs
    without Doppler velocities: the smoother's start with an IMU needs a heading."""
    n = sol.t_gps_s.shape[0]
    v = np.full((n, 3), np.nan)
    sig = np.full(n, np.nan)
    solved = np.flatnonzero(sol.solved)
    if solved.size < 2:
        return v, sig
    ts = sol.t_gps_s[solved]
    j = np.searchsorted(ts, sol.t_gps_s - _FD_BASELINE_S, side="right") - 1
    ok = sol.solved & (j >= 0)
    jj = solved[np.clip(j, 0, None)]
    dt = sol.t_gps_s - sol.t_gps_s[jj]
    ok &= (dt >= _FD_BASELINE_S) & (dt <= 2 * _FD_BASELINE_S)
    v[ok] = (sol.p_ecef_m[ok] - sol.p_ecef_m[jj[ok]]) / dt[ok, None]
    sig[ok] = math.sqrt(2.0) * _SPP_POSITION_SIGMA_M / dt[ok]
    return v, sig


def _start_velocity(sol: SppSolution, v_fd: NDArray, v_fd_sigma: NDArray, i: int) -> tuple[NDArray, float]:
    """The epoch's single-point velocity (sigma 0: the configured prior), else the
    position-difference one with its sigma (NaN velocity if neither)."""
    v = sol.v_ecef_mps[i]
    if np.all(np.isfinite(v)):
        return v, 0.0
    if np.isfinite(v_fd_sigma[i]):
        return v_fd[i], float(v_fd_sigma[i])
    return v, 0.0


def _ready(est: FgoEstimator, v: NDArray, v_sigma: float, t: float, cfg: FgoConfig, static_since: float | None) -> bool:
    """Start the smoother now? Without an IMU: at the first fix. With one: once moving
    (yaw from the velocity ``v``, ECEF m/s, clearly above its noise ``v_sigma``), or after
    ``max_static_wait_s`` at rest."""
    if not est.has_imu or cfg.static:
        return True
    if np.all(np.isfinite(v)) and np.linalg.norm(v) >= max(cfg.align_speed_mps, 2 * v_sigma):
        return True
    return static_since is not None and t - static_since >= cfg.max_static_wait_s


def _with_status(result: RunResult, est: FgoEstimator, k_of_epoch: NDArray, n_factors: NDArray,
                 skip_reason: NDArray, copy_of: NDArray, restarts: int, restarts_diverged: int) -> RunResult:
    """The per-epoch status (see :data:`EPOCH_STATUS`); duplicated epochs copy their twin."""
    status = result.source.astype("<U9")
    fgo = result.source == TrajectorySource.FGO.value
    status[fgo & (n_factors == 0)] = "predicted"
    for i in np.flatnonzero(fgo).tolist():
        why = est.segment_starts.get(int(k_of_epoch[i]))
        if why in ("reset", "restart"):
            status[i] = why
    dup = np.flatnonzero(copy_of >= 0)
    per_epoch = {}
    if dup.size:
        src = copy_of[dup]
        for name in ("p_ecef_m", "p_body_ecef_m", "p_online_ecef_m", "p_online_body_ecef_m", "v_ecef_mps", "clk_m",
                     "drift_mps", "source", "p_sd_enu_m"):
            if getattr(result, name) is None:
                continue
            a = getattr(result, name).copy()
            a[dup] = a[src]
            per_epoch[name] = a
        status[dup] = "duplicate"
    return replace(result, **per_epoch, status=status, skip_reason=skip_reason, restarts=restarts,
                   restarts_diverged=restarts_diverged)


def _clean_epochs(stream: EpochStream, sigma: NDArray) -> NDArray[np.bool_]:
    """(E,) whether every candidate row of an epoch is usable as the stream gives it (with the
    pseudorange sigmas ``sigma``): :func:`fgo.smoother.usable_rows` once for the whole log, so
    that such an epoch skips the check of each row (``EpochObservations.checked_finite``)."""
    pr_ok, d_ok = usable_rows(stream.pr_corrected_m, sigma, stream.sat_p_ecef_m, stream.table.doppler_hz,
                              stream.wavelength_m, stream.doppler_sigma_mps, stream.sat_p_ecef_m,
                              stream.sat_v_ecef_mps, stream.sat_clk_drift_sps)
    clean = np.ones(stream.n_epochs, dtype=bool)
    clean[stream.epoch[~(pr_ok & d_ok)]] = False
    return clean


def _epoch_observations(ge: GateEpoch, keep: NDArray, usable: NDArray, sigma: NDArray, stream: EpochStream,
                        sl: slice, sol: SppSolution, i: int, cfg: FgoConfig, clean: bool = False) -> EpochObservations:
    """The factors' inputs: kept pseudoranges; Dopplers of kept rows (or of all usable rows
    when ``cfg.gate_doppler`` is false). ``clean``: every row of the epoch is known usable
    (:func:`_clean_epochs`), so is every subset."""
    d_sel = keep if cfg.gate_doppler else usable
    lam_all = stream.wavelength_m[sl]
    dop_all = ge.epoch.doppler_hz
    if keep.all() and d_sel.all() and (clean or (np.isfinite(dop_all).all() and np.isfinite(lam_all).all())):
        # Everything kept (the common case): the epoch's views as they are, no gathers.
        eo = EpochObservations(
            clock_system=ge.clock_system, pr_corrected_m=ge.pr_corrected_m, pr_sigma_m=sigma,
            sat_p_ecef_m=ge.sat_p_ecef_m, doppler_clock_system=ge.clock_system, doppler_hz=dop_all,
            wavelength_m=lam_all, doppler_sat_p_ecef_m=ge.sat_p_ecef_m, sat_v_ecef_mps=ge.sat_v_ecef_mps,
            sat_clk_drift_sps=ge.sat_clk_drift_sps, doppler_sigma_mps=stream.doppler_sigma_mps[sl],
            spp_clk_m=_spp_clock_m(sol, i), sat_id=ge.sat_id, doppler_sat_id=ge.sat_id,
        )
        return eo.checked_finite() if clean else eo
    k = np.flatnonzero(keep)
    d = np.flatnonzero(d_sel)
    d = d[np.isfinite(dop_all[d]) & np.isfinite(lam_all[d])]
    eo = EpochObservations(
        clock_system=ge.clock_system[k], pr_corrected_m=ge.pr_corrected_m[k], pr_sigma_m=sigma[k],
        sat_p_ecef_m=ge.sat_p_ecef_m[k],
        doppler_clock_system=ge.clock_system[d], doppler_hz=dop_all[d], wavelength_m=lam_all[d],
        doppler_sat_p_ecef_m=ge.sat_p_ecef_m[d], sat_v_ecef_mps=ge.sat_v_ecef_mps[d],
        sat_clk_drift_sps=ge.sat_clk_drift_sps[d], doppler_sigma_mps=stream.doppler_sigma_mps[sl][d],
        spp_clk_m=_spp_clock_m(sol, i), sat_id=ge.sat_id[k], doppler_sat_id=ge.sat_id[d],
    )
    return eo.checked_finite() if clean else eo


def _assemble(gate, obs, sol, stream, est, final, k_of_epoch, keep, p_nlos, sigma_pred, sigma_used, el, az, pr_corr,
              wall_s, timings) -> RunResult:
    n_ep, n_sys = obs.n_epochs, len(sol.systems)
    p = np.full((n_ep, 3), np.nan)
    p_body = np.full((n_ep, 3), np.nan)
    p_online = np.full((n_ep, 3), np.nan)
    p_online_body = np.full((n_ep, 3), np.nan)
    v = np.full((n_ep, 3), np.nan)
    clk = np.full((n_ep, n_sys), np.nan)
    drift = np.full(n_ep, np.nan)
    source = np.full(n_ep, TrajectorySource.NONE.value, dtype="<U4")
    sd_rows: list[int] = []
    sd_states: list[EpochState] = []
    sd_cov: list[NDArray] = []
    batch = est.config.smoother.solver is SolverKind.BATCH
    rows, states, onlines = [], [], []
    for i in np.flatnonzero(k_of_epoch >= 0).tolist():
        k = int(k_of_epoch[i])
        s: EpochState | None = final.get(k)
        if s is None:
            continue
        rows.append(i)
        states.append(s)
        onlines.append(est.online[k])
        cov = est.pose_cov.get(k)
        if cov is not None and not batch:  # the fixed-lag covariance belongs to the fixed-lag state
            sd_rows.append(i)
            sd_states.append(s)
            sd_cov.append(cov)
    if rows:  # all epochs at once (the estimator's antenna_ecef, one epoch at a time, took ~40 us each)
        p[rows], v[rows], p_body[rows] = est.antennas_ecef(states)
        p_online[rows], _v, p_online_body[rows] = est.antennas_ecef(onlines)
        clk[rows] = np.array([s.clk_s for s in states]) * C
        drift[rows] = np.array([s.drift_sps for s in states]) * C
        source[rows] = TrajectorySource.FGO.value
    p_sd = None
    if est.config.position_covariance:
        p_sd = np.full((n_ep, 3), np.nan)
        if sd_rows:
            p_sd[sd_rows] = est.position_sd_enu_m(sd_states, np.array(sd_cov))
    spp_rows = (source == TrajectorySource.NONE.value) & sol.solved
    p[spp_rows] = sol.p_ecef_m[spp_rows]
    p_body[spp_rows] = sol.p_ecef_m[spp_rows]
    p_online[spp_rows] = sol.p_ecef_m[spp_rows]
    p_online_body[spp_rows] = sol.p_ecef_m[spp_rows]
    v[spp_rows] = sol.v_ecef_mps[spp_rows]
    clk[spp_rows] = sol.clk_m[spp_rows]
    source[spp_rows] = TrajectorySource.SPP.value

    # Post-fit pseudorange residuals w.r.t. the final trajectory, all candidates at once.
    e = stream.epoch
    clk_obs = np.full(e.shape, np.nan)
    for j, s_ in enumerate(sol.systems):
        sel = stream.clock_system == s_
        clk_obs[sel] = clk[e[sel], j]
    residual = pr_corr - geometric_range_m(rx_ecef_m=p[e], sat_ecef_m=stream.sat_p_ecef_m) - clk_obs
    n_cand = np.diff(stream.start)
    n_kept = np.bincount(stream.epoch[keep], minlength=n_ep)
    origin = est.frame.origin_ecef_m if est.frame is not None else np.full(3, np.nan)
    return RunResult(
        gate=gate.name, t_gps_s=obs.epoch_t_gps_s.copy(), source=source, p_ecef_m=p, p_body_ecef_m=p_body, p_online_ecef_m=p_online, p_online_body_ecef_m=p_online_body,
        v_ecef_mps=v, clk_m=clk, drift_mps=drift, systems=sol.systems, n_candidates=n_cand.astype(np.int64),
        n_kept=n_kept.astype(np.int64), obs_row=stream.row, obs_epoch=stream.epoch, keep=keep, p_nlos=p_nlos,
        sigma_pred_m=sigma_pred, el_rad=el, az_rad=az, pr_sigma_m=sigma_used, residual_m=residual, ls_residual_m=stream.ls_residual_m, wall_s=wall_s,
        resets=est.resets, clock_jumps=est.clock_jumps, key_interval_s=est.key_interval_s,
        key_states=est.key_states, origin_ecef_m=origin, timings_s=timings, p_sd_enu_m=p_sd,
    )
