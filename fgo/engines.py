"""The smoother's engines: a fixed-lag smoother on GTSAM's ``ISAM2`` (and, for comparison, on
``IncrementalFixedLagSmoother``), plus the copy of the whole graph that ``SolverKind.BATCH``
solves once more at the end.

:class:`FixedLagEngine` marginalises epochs older than ``lag_s`` as Bayes-tree leaves, in chunks
of ``marginalize_every_s`` (the window holds between ``lag_s`` and ``lag_s +
marginalize_every_s`` seconds); see its docstring for why not ``IncrementalFixedLagSmoother``.
Relinearisation thresholds are per state type: pseudorange and Doppler factors are linear in
the clocks and nearly linear in position (a 10 m error changes a range's linearisation by
< 1e-5 m), so only attitude (which the IMU factors are sensitive to) is relinearised often.

An engine knows keys, times and factors, not what they mean: the estimator
(:class:`fgo.smoother.FgoEstimator`) builds the graph and reads states back as
:class:`EpochState`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray

from fgo.config import SmootherConfig, SolverKind
from fgo.keys import CLOCK_SYMBOLS, STATE_SYMBOLS, EpochKeys
from plumbing.errors import FgoError

__all__ = ["EpochState", "SmootherFailure", "FixedLagEngine", "IflEngine"]


class SmootherFailure(FgoError):
    """GTSAM could not solve the graph (e.g. an indeterminate system); the run resets."""


def _gtsam_message(err: Exception) -> str:
    """GTSAM's exception text without its multi-line explanation: the first sentence."""
    text = " ".join(str(err).split())
    return text.split(" Thrown when")[0][:160]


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
        self._isam = gtsam.ISAM2(self._make_params(config))
        self._window: dict[int, tuple[float, list[int]]] = {}  # epoch k -> (t, keys) still in the smoother
        self._latest_t = -math.inf
        self._t0: float | None = None
        self._chunk_of: dict[float, int] = {}
        self.persistent_keys: list[int] = []
        self.keep_batch = config.solver is SolverKind.BATCH
        self.batch_graph = gtsam.NonlinearFactorGraph()
        self.batch_values = gtsam.Values()

    @staticmethod
    def _make_params(c: SmootherConfig) -> gtsam.ISAM2Params:
        p = gtsam.ISAM2Params()
        th = gtsam.ISAM2ThresholdMap()
        th.insert((STATE_SYMBOLS["pose"], np.array([c.relinearize_rotation_rad] * 3 + [c.relinearize_position_m] * 3)))
        th.insert((STATE_SYMBOLS["velocity"], np.full(3, c.relinearize_velocity_mps)))
        th.insert((STATE_SYMBOLS["bias"], np.array([c.relinearize_accel_bias_mps2] * 3 + [c.relinearize_gyro_bias_radps] * 3)))
        th.insert((STATE_SYMBOLS["zero_bias"], np.full(6, 1.0)))
        th.insert((STATE_SYMBOLS["zero_clock"], np.array([1.0])))
        # Clock states enter linearly (seconds): never worth relinearising.
        th.insert((STATE_SYMBOLS["drift"], np.array([1.0])))
        for s in CLOCK_SYMBOLS.values():
            th.insert((s, np.array([1.0])))
        p.setRelinearizeThreshold(th)
        p.relinearizeSkip = c.relinearize_skip
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(c.wildfire_threshold))
        p.setFactorization(c.factorization.value)
        # A marginalised factor leaves an empty slot in ISAM2's factor graph; without reuse the
        # graph grows by every factor ever added and the updates slow down with the drive's
        # length (measured, 3600 s at 10 Hz: 1.9 ms per epoch in the first tenth, 3.7 ms in
        # the last; with reuse 1.8 and 2.5 ms). Same maths: estimates move by < 1e-9 m (the
        # factors' order in the graph changes the rounding).
        p.findUnusedFactorSlots = True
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
               values: gtsam.Values, *, touched: int | None = None) -> None:
        """Add the factors and new states of ``epochs`` ((k, t, new keys), time order) in one update.

        ``epochs`` may be empty when the factors only involve states already in the window
        (``touched``: the newest epoch they involve). Constraint groups keep the oldest chunks
        at the leaves of the Bayes tree (see :meth:`_groups`).
        """
        t_gps_s = epochs[-1][1] if epochs else self._latest_t
        for k, t, keys in epochs:
            self._window[k] = (t, keys)
        self._latest_t = max(self._latest_t, t_gps_s)
        groups = self._groups(newest=[k for k, _t, _keys in epochs] or [touched])
        try:
            self._isam.update(graph, values, [], groups)
        except (RuntimeError, ValueError, IndexError) as err:
            raise SmootherFailure(f"GTSAM update at t = {t_gps_s:.3f} failed: {_gtsam_message(err)}") from None
        self._keep_for_batch(graph, values)

    def _keep_for_batch(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """With ``SolverKind.BATCH``: the update's factors and values join the whole graph."""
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
        update surely re-eliminates (the newest epochs and the window's epoch before them: with
        key states (``key_interval_s``) epoch numbers skip the carried epochs).
        """
        first_new = min(newest)
        c0 = min(self._chunk(t) for t, _ in self._window.values())
        top = self._chunk(self._latest_t) - c0 + 1
        sure = sum(len(self._window[k][1]) for k in newest)
        before = [k for k in self._window if k < first_new]  # the window's epoch before the new ones
        if before:
            sure += len(self._window[max(before)][1])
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
    @property
    def _estimates(self):
        """The GTSAM object the estimates are read from."""
        return self._isam

    def state(self, keys: EpochKeys, t_gps_s: float, with_bias: bool) -> EpochState:
        """Epoch ``keys.k``'s current estimate (it must still be in the window)."""
        try:
            return _read_state(self._estimates, keys, t_gps_s, with_bias, self.systems)
        except (RuntimeError, IndexError, ValueError) as err:
            raise SmootherFailure(f"reading epoch {keys.k} from the smoother failed: {_gtsam_message(err)}") from None

    def pose_covariance(self, keys: EpochKeys) -> NDArray[np.float64] | None:
        """Marginal covariance (6, 6) of epoch ``keys.k``'s pose in the smoother now, in GTSAM's
        Pose3 tangent order (rotation rad, then translation m, both in the body frame), or
        None if GTSAM cannot give it. Cheapest for the oldest epochs of the window (Bayes-tree
        leaves, what :meth:`leaving` names): ISAM2 reuses its cached separator marginals."""
        try:
            return np.asarray(self._estimates.marginalCovariance(keys.pose), dtype=np.float64)
        except (RuntimeError, IndexError, ValueError):
            return None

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
        self._ifl = gtsam.IncrementalFixedLagSmoother(config.lag_s, self._make_params(config))
        self._isam = None

    def dropped_by_update(self, t_gps_s: float) -> list[int]:
        cutoff = max(t_gps_s, self._latest_t) - self.config.lag_s
        return sorted(k for k, (t, _) in self._window.items() if t < cutoff)

    def leaving(self, t_gps_s: float) -> list[int]:
        return []

    def update(self, epochs, graph, values, *, touched: int | None = None) -> None:
        t_gps_s = epochs[-1][1] if epochs else self._latest_t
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
        self._keep_for_batch(graph, values)

    @property
    def _estimates(self):
        return self._ifl


