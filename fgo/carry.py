"""GNSS epochs between key states: carried onto the last key state and merged per signal.

At a high receiver rate (10 Hz) most of a fixed-lag smoother's time goes into states and
factors that add little: the IMU already ties 0.1 s apart to centimetres. With
``SmootherConfig.key_interval_s`` the estimator (:class:`fgo.smoother.FgoEstimator`) makes new
states only every ``key_interval_s``; an epoch in between is *carried* onto the last key state
K: its motion relative to K is the motion model's prediction (IMU preintegration, odometry or
constant velocity), so each of its observations becomes a measurement of K's states:

- pseudorange: the antenna at the epoch is ``t_K + R_K·l'`` with the lever
  ``l' = R_Aᵀ(p_ant − t_A)`` (A: K's state the prediction started from, p_ant the predicted
  antenna, navigation frame), and the receiver clock ``clk_K + (clk_pred − clk_A)``;
- Doppler: the velocity is ``v_K + (v_pred − v_A)`` (navigation frame), the drift K's.

Rows of the same signal (satellite + RINEX code) carried onto K in one batch are then merged
into one factor by their weighted mean (weights 1/σ², σ of the mean = (Σ 1/σ²)^-½): for
measurements whose model is linear over the batch this is the same least-squares information.
The mean is formed at the rows' common linearisation point: each row's predicted value (range,
or range rate) is removed at its own geometry and the merged row's is added back at the mean
geometry (mean satellite position and velocity, mean antenna position), so at the prediction
the merged factor's residual is exactly the weighted mean of the rows' residuals, and its
Jacobians are the weighted means of theirs (the line of sight turns by ~1e-4 rad in 0.5 s).
A robust kernel then acts on the merged residual of each signal, not on each row.

:func:`carry_state` gives a carried epoch its estimate from K's (the same relation the factors
used), so every epoch keeps a trajectory row. Frames: navigation frame (ENU at the first fix)
for poses and the lever, ECEF for satellites and antennas; metres, seconds, hertz.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from fgo.engines import EpochState
from gnss_io.corrections import geometric_range_m
from gnss_io.types import SPEED_OF_LIGHT_MPS
from gnss_io.vec3 import cross3, cross_rows, dot3

__all__ = ["KeyAnchor", "CarriedRows", "CarryBucket", "MergedPseudoranges", "MergedDopplers", "carry_state", "carry_states",
           "carried_lever_m", "carried_rows", "AUTO_KEY_INTERVAL_S", "SETTLE_S", "declares_lever_arm",
           "resolve_key_interval"]

FloatArray = NDArray[np.float64]

#: the key interval ``key_interval_s = None`` ("auto") chooses for a log with an IMU and a lever
#: arm declared (docs/fgo.md, "Key states": as accurate as states at every epoch there, ~2x faster)
AUTO_KEY_INTERVAL_S = 0.5
#: after the smoother (re)starts, or GNSS returns after more than a second without, every epoch
#: gets states of its own for this long: the prediction's velocity is then least certain, and a
#: carried epoch takes it as exact (measured on tests/test_fgo_starved.py's damages, docs/fgo.md)
SETTLE_S = 5.0


def declares_lever_arm(lever_body_m) -> bool:
    """Whether a log's antenna lever arm (3,) body frame, m, or None is declared: zero or None
    is how a log says it does not know it (the antenna then sits at the IMU)."""
    return lever_body_m is not None and bool(np.any(np.asarray(lever_body_m, dtype=np.float64) != 0.0))


def resolve_key_interval(key_interval_s: float | None, has_imu: bool, lever_body_m) -> float:
    """The key interval an estimator uses, s: ``key_interval_s`` as given, or for ``None``
    ("auto") :data:`AUTO_KEY_INTERVAL_S` when there is an IMU and a non-zero lever arm, else 0
    (states at every epoch). A log that declares no lever arm leaves the antenna's motion about
    the IMU unmodelled, which per-epoch velocity states absorb and carried epochs do not (the
    walk, docs/fgo.md)."""
    if key_interval_s is not None:
        return float(key_interval_s)
    return AUTO_KEY_INTERVAL_S if (has_imu and declares_lever_arm(lever_body_m)) else 0.0


@dataclass(frozen=True)
class KeyAnchor:
    """The key state epochs are carried onto: smoother epoch ``k`` and the state ``A`` at its
    time that the following predictions started from (its linearisation value or its estimate)."""

    k: int
    state: EpochState


@dataclass(frozen=True)
class CarriedRows:
    """One epoch's GNSS rows, moved to its key state (see the module docstring).

    Pseudorange rows (m,): ``pr_key`` (signal names), ``pr_clock_system``, ``pr_m`` (with the
    clock increment since A removed), ``pr_sigma_m``, ``pr_sat_p_ecef_m`` (m, 3), and
    ``pr_antenna_ecef_m`` (3,), the antenna of their geometry (both moved by −u, see
    :func:`carried_rows`).
    Doppler rows (q,): ``d_key``, ``doppler_hz``, ``wavelength_m``, ``d_sat_p_ecef_m``,
    ``d_sat_v_ecef_mps``, ``d_sat_clk_drift_sps``, ``d_sigma_mps``.
    The epoch: ``lever_body_m`` (3,) the antenna seen from K's body (l'), ``antenna_ecef_m``
    (3,) predicted antenna, ``antenna_v_ecef_mps`` (3,) its predicted velocity including the
    lever's rotation, ``omega_body_radps`` (3,). ``is_anchor``: the epoch is A itself (its rows
    go in unchanged).
    """

    pr_key: NDArray[np.str_]
    pr_clock_system: NDArray[np.str_]
    pr_m: FloatArray
    pr_sigma_m: FloatArray
    pr_sat_p_ecef_m: FloatArray
    pr_antenna_ecef_m: FloatArray
    d_key: NDArray[np.str_]
    doppler_hz: FloatArray
    wavelength_m: FloatArray
    d_sat_p_ecef_m: FloatArray
    d_sat_v_ecef_mps: FloatArray
    d_sat_clk_drift_sps: FloatArray
    d_sigma_mps: FloatArray
    lever_body_m: FloatArray
    antenna_ecef_m: FloatArray
    antenna_v_ecef_mps: FloatArray
    omega_body_radps: FloatArray
    is_anchor: bool


@dataclass(frozen=True)
class MergedPseudoranges:
    """Factor rows (n,) on the key state: ``lever_body_m`` (n, 3) per row, or (3,) for all."""

    clock_system: NDArray[np.str_]
    pr_m: FloatArray
    sigma_m: FloatArray
    sat_p_ecef_m: FloatArray
    lever_body_m: FloatArray


@dataclass(frozen=True)
class MergedDopplers:
    """Factor rows (n,) on the key state: nominal antenna and body rate (n, 3) per row, or (3,) for all."""

    doppler_hz: FloatArray
    wavelength_m: FloatArray
    sat_p_ecef_m: FloatArray
    sat_v_ecef_mps: FloatArray
    sat_clk_drift_sps: FloatArray
    sigma_mps: FloatArray
    rx_nominal_ecef_m: FloatArray
    omega_body_radps: FloatArray


@dataclass
class CarryBucket:
    """The rows carried onto one key state since the last emit, merged by :meth:`merged`."""

    anchor: KeyAnchor
    epochs: list[CarriedRows] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.epochs)

    def add(self, rows: CarriedRows) -> None:
        self.epochs.append(rows)

    def merged(self, R_ecef_nav: FloatArray, lever_body_m: FloatArray
               ) -> tuple[MergedPseudoranges, MergedDopplers]:
        """The bucket's factor rows: each signal's rows merged (module docstring), in the order
        of the signals' first rows. The key state's own epoch alone gives its rows as they are."""
        epochs = self.epochs
        if len(epochs) == 1 and epochs[0].is_anchor:
            return _single(epochs[0])
        pr_groups = _groups_of([e.pr_key for e in epochs])
        # Every row with its Doppler (the common case) names the same signals in the same order:
        # grouped once
        same = all(e.d_key is e.pr_key for e in epochs)
        d_groups = pr_groups if same else _groups_of([e.d_key for e in epochs])
        return (_merge_pseudoranges(epochs, pr_groups),
                _merge_dopplers(epochs, d_groups, self.anchor.state, np.asarray(R_ecef_nav),
                                np.asarray(lever_body_m)))


def _single(e: CarriedRows) -> tuple[MergedPseudoranges, MergedDopplers]:
    return (MergedPseudoranges(e.pr_clock_system, e.pr_m, e.pr_sigma_m, e.pr_sat_p_ecef_m, e.lever_body_m),
            MergedDopplers(e.doppler_hz, e.wavelength_m, e.d_sat_p_ecef_m, e.d_sat_v_ecef_mps, e.d_sat_clk_drift_sps,
                           e.d_sigma_mps, e.antenna_ecef_m, e.omega_body_radps))


def _groups_of(keys: list[NDArray[np.str_]]) -> tuple[NDArray[np.int64], NDArray[np.int64], int]:
    """:func:`_groups` of the epochs' rows one after the other. When every epoch names the same
    signals in the same order (the common case: the same satellites tracked over a key
    interval) they are the rows' positions in the epoch, without the sort."""
    first = keys[0]
    n = first.shape[0]
    if all(k is first or np.array_equal(k, first) for k in keys[1:]) \
            and len(set(first.tolist())) == n:  # (np.unique would import numpy.ma on first use: 16 ms)
        return np.tile(np.arange(n, dtype=np.int64), len(keys)), np.arange(n, dtype=np.int64), n
    return _groups(np.concatenate(keys))


def _groups(keys: NDArray[np.str_]) -> tuple[NDArray[np.int64], NDArray[np.int64], int]:
    """(group of each row, first row of each group, number of groups), groups in order of first row."""
    if keys.dtype.kind == "U" and keys.dtype.itemsize <= 12:
        # Up to three characters (RINEX satellite names): one integer per name, much faster to
        # group than the strings.
        codes = np.zeros((keys.shape[0], 3), dtype=np.int64)
        width = keys.dtype.itemsize // 4
        codes[:, :width] = np.ascontiguousarray(keys).view(np.int32).reshape(-1, width)
        keys = (codes[:, 0] << 42) | (codes[:, 1] << 21) | codes[:, 2]
    n = keys.shape[0]
    # np.unique's steps without its argument handling (~25 us of a ~40 us call on ~130 rows):
    # a stable sort keeps each group's first row first
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.empty(n, dtype=bool)
    starts[:1] = True
    np.not_equal(ks[1:], ks[:-1], out=starts[1:])
    first_sorted = order[starts]                   # first row of each group, groups by key
    by_first = np.argsort(first_sorted)            # groups by first row (the rows are distinct)
    rank = np.empty_like(by_first)
    rank[by_first] = np.arange(by_first.shape[0])
    g = np.empty(n, dtype=np.int64)
    g[order] = rank[np.cumsum(starts) - 1]
    return g, first_sorted[by_first], by_first.shape[0]


@dataclass(frozen=True)
class _Means:
    """Weighted means per group: ``M`` (groups, rows) with Σ_rows M = 1, ``W`` (groups,) Σ 1/σ²."""

    M: FloatArray
    W: FloatArray
    first: NDArray[np.int64]

    @classmethod
    def of(cls, groups: tuple[NDArray[np.int64], NDArray[np.int64], int], sigma: FloatArray) -> "_Means":
        g, first, n = groups
        w = 1.0 / sigma**2
        W = np.bincount(g, weights=w, minlength=n)
        M = np.zeros((n, g.shape[0]))
        M[g, np.arange(g.shape[0])] = w / W[g]
        return cls(M, W, first)


def _merge_pseudoranges(epochs: list[CarriedRows], groups) -> MergedPseudoranges:
    counts = [e.pr_m.shape[0] for e in epochs]
    if groups[0].shape[0] == 0:
        e = epochs[0]
        return MergedPseudoranges(e.pr_clock_system[:0], np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
    mean = _Means.of(groups, np.concatenate([e.pr_sigma_m for e in epochs]))
    sat = np.concatenate([e.pr_sat_p_ecef_m for e in epochs])
    ant = np.repeat(np.array([e.pr_antenna_ecef_m for e in epochs]), counts, axis=0)
    lever = np.repeat(np.array([e.lever_body_m for e in epochs]), counts, axis=0)
    pr = np.concatenate([e.pr_m for e in epochs])
    # Each row's range removed at its own geometry, the mean geometry's added back: at the
    # prediction the merged residual is the weighted mean of the rows' residuals.
    cols = mean.M @ np.column_stack([sat, ant, lever, pr - geometric_range_m(rx_ecef_m=ant, sat_ecef_m=sat)])
    sat_bar, ant_bar, lever_bar, shift = cols[:, 0:3], cols[:, 3:6], cols[:, 6:9], cols[:, 9]
    pr_bar = shift + geometric_range_m(rx_ecef_m=ant_bar, sat_ecef_m=sat_bar)
    clock_system = np.concatenate([e.pr_clock_system for e in epochs])[mean.first]
    return MergedPseudoranges(clock_system, pr_bar, 1.0 / np.sqrt(mean.W), sat_bar, lever_bar)


def _range_rate_mps(ant: FloatArray, ant_v: FloatArray, sat: FloatArray, sat_v: FloatArray) -> FloatArray:
    """Geometric range rate e·(v_sat − v_ant), e the unit line of sight antenna → satellite (m/s)."""
    los = sat - ant
    return dot3(los, sat_v - ant_v) / np.sqrt(dot3(los, los))


def _merge_dopplers(epochs: list[CarriedRows], groups, anchor: EpochState, R_ecef_nav: FloatArray,
                    lever_body_m: FloatArray) -> MergedDopplers:
    counts = [e.doppler_hz.shape[0] for e in epochs]
    if groups[0].shape[0] == 0:
        z = np.zeros(0)
        return MergedDopplers(z, z, np.zeros((0, 3)), np.zeros((0, 3)), z, z, np.zeros((0, 3)), np.zeros((0, 3)))
    mean = _Means.of(groups, np.concatenate([e.d_sigma_mps for e in epochs]))
    lam = np.concatenate([e.wavelength_m for e in epochs])
    dop = np.concatenate([e.doppler_hz for e in epochs])
    sat = np.concatenate([e.d_sat_p_ecef_m for e in epochs])
    sat_v = np.concatenate([e.d_sat_v_ecef_mps for e in epochs])
    drift = np.concatenate([e.d_sat_clk_drift_sps for e in epochs])
    ant = np.repeat(np.array([e.antenna_ecef_m for e in epochs]), counts, axis=0)
    ant_v = np.repeat(np.array([e.antenna_v_ecef_mps for e in epochs]), counts, axis=0)
    omega = np.repeat(np.array([e.omega_body_radps for e in epochs]), counts, axis=0)
    # D = (e·(v_ant − v_sat) − c·(d_rx − d_sat)) / λ (FACTS.md: range rate = −λ·D). The
    # receiver drift is the key state's for every row, the satellite drift goes in as its mean.
    rr_rows = _range_rate_mps(ant, ant_v, sat, sat_v)
    cols = mean.M @ np.column_stack([sat, sat_v, ant, omega, drift, dop + rr_rows / lam])
    sat_bar, sat_v_bar, ant_bar, omega_bar = cols[:, 0:3], cols[:, 3:6], cols[:, 6:9], cols[:, 9:12]
    drift_bar, dop_rr = cols[:, 12], cols[:, 13]
    # The merged factor's antenna velocity at the key state's linearisation value A: its
    # velocity plus the lever's rotation at the mean body rate (navigation frame -> ECEF).
    R_a = anchor.pose.rotation().matrix()
    ant_v_bar = (np.asarray(anchor.v_nav_mps)[None, :] + cross_rows(omega_bar, lever_body_m) @ R_a.T) @ R_ecef_nav.T
    lam_g = lam[mean.first]
    dop_bar = dop_rr - _range_rate_mps(ant_bar, ant_v_bar, sat_bar, sat_v_bar) / lam_g
    return MergedDopplers(dop_bar, lam_g, sat_bar, sat_v_bar, drift_bar, 1.0 / np.sqrt(mean.W), ant_bar, omega_bar)


def carry_state(key_estimate: EpochState, anchor: EpochState, pred: EpochState,
                gravity_nav_mps2: FloatArray | None = None) -> EpochState:
    """A carried epoch's estimate from its key state's (``key_estimate`` = K's estimate, ``anchor``
    = A, ``pred`` = the epoch's prediction from A).

    With ``gravity_nav_mps2`` (the IMU model's gravity, navigation frame) the motion is the IMU
    integration from K's estimate instead of A: the preintegrated increments in A's body frame,
    Δp = R_Aᵀ(p − p_A − v_A·Δt − ½g·Δt²), Δv = R_Aᵀ(v − v_A − g·Δt), ΔR = R_Aᵀ·R, applied to
    K (exact for GTSAM's preintegration up to the bias change between A and K's estimate, whose
    effect over a carried interval of ≤ 0.5 s is below a millimetre). Without it (a motion model
    that is not an IMU), the relation the factors assumed: pose = T_K · (T_A⁻¹ · T_pred) with its
    position moved by (v_K − v_A)·Δt, velocity = v_pred + (v_K − v_A). Clocks = clk_K + (clk_pred
    − clk_A), the key state's drift and IMU bias."""
    return carry_states(key_estimate, [(anchor, pred)], gravity_nav_mps2)[0]


def carry_states(key_estimate: EpochState, carried: list[tuple[EpochState, EpochState]],
                 gravity_nav_mps2: FloatArray | None = None) -> list[EpochState]:
    """:func:`carry_state` of each (anchor, prediction) of ``carried`` onto one key estimate:
    what depends only on the key estimate and the anchor is computed once per anchor."""
    v_k = np.asarray(key_estimate.v_nav_mps, dtype=np.float64)
    out = []
    if gravity_nav_mps2 is None:
        for anchor, pred in carried:
            dt = pred.t_gps_s - anchor.t_gps_s
            v_a = np.asarray(anchor.v_nav_mps, dtype=np.float64)
            v = np.asarray(pred.v_nav_mps, dtype=np.float64)
            pose = key_estimate.pose.compose(anchor.pose.between(pred.pose))
            pose = gtsam.Pose3(pose.rotation(), pose.translation() + (v_k - v_a) * dt)
            out.append(EpochState(t_gps_s=pred.t_gps_s, pose=pose, v_nav_mps=v + (v_k - v_a), bias=key_estimate.bias,
                                  clk_s=key_estimate.clk_s + (pred.clk_s - anchor.clk_s),
                                  drift_sps=key_estimate.drift_sps))
        return out
    g = np.asarray(gravity_nav_mps2, dtype=np.float64)
    R_k = key_estimate.pose.rotation()
    Rk = R_k.matrix()
    t_k = key_estimate.pose.translation()
    last = None
    for anchor, pred in carried:
        if anchor is not last:
            last = anchor
            v_a = np.asarray(anchor.v_nav_mps, dtype=np.float64)
            R_a = anchor.pose.rotation()
            Ra_T = R_a.matrix().T
            t_a = anchor.pose.translation()
        dt = pred.t_gps_s - anchor.t_gps_s
        v = np.asarray(pred.v_nav_mps, dtype=np.float64)
        half_g_dt2, g_dt = 0.5 * g * dt * dt, g * dt
        dp = Ra_T @ (pred.pose.translation() - t_a - v_a * dt - half_g_dt2)
        dvel = Ra_T @ (v - v_a - g_dt)
        p = t_k + v_k * dt + half_g_dt2 + Rk @ dp
        pose = gtsam.Pose3(R_k.compose(R_a.between(pred.pose.rotation())), p)
        out.append(EpochState(t_gps_s=pred.t_gps_s, pose=pose, v_nav_mps=v_k + g_dt + Rk @ dvel, bias=key_estimate.bias,
                              clk_s=key_estimate.clk_s + (pred.clk_s - anchor.clk_s),
                              drift_sps=key_estimate.drift_sps))
    return out


def carried_rows(anchor: EpochState, pred: EpochState, obs, *, clock_index: NDArray[np.int64] | None,
                 antenna_ecef_m: FloatArray, omega_body_radps: FloatArray, lever_body_m: FloatArray,
                 R_ecef_nav: FloatArray, use_doppler: bool, gravity_nav_mps2: FloatArray | None = None
                 ) -> CarriedRows:
    """One epoch's rows (``obs``: a :class:`fgo.smoother.EpochObservations`) moved onto the key
    state whose state A is ``anchor``, given the epoch's prediction ``pred`` from A.

    ``clock_index`` (m,): each pseudorange row's column of the clock arrays. ``antenna_ecef_m``:
    the predicted antenna (ECEF, m); ``omega_body_radps``: the body rate at the epoch. With
    ``pred is anchor`` (the key state's own epoch) the rows go in unchanged.

    ``gravity_nav_mps2`` (an IMU's motion model): of the displacement since A, the part that
    does not turn with the body, u = v_A·Δt + ½g·Δt², moves the satellites (by −u) instead of
    entering the lever, so that a correction of the key state's attitude turns only the
    IMU-measured part R_A·Δp (a 0.1 rad yaw correction at 10 m/s over 0.4 s would otherwise
    move the carried antenna by 0.4 m)."""
    own = pred is anchor
    pr = obs.pr_corrected_m
    sat_pr = obs.sat_p_ecef_m
    ant_pr = np.asarray(antenna_ecef_m)
    if own:
        lever = np.asarray(lever_body_m, dtype=np.float64)
    else:
        u_nav = np.zeros(3)
        if gravity_nav_mps2 is not None:
            dt = pred.t_gps_s - anchor.t_gps_s
            u_nav = np.asarray(anchor.v_nav_mps) * dt + 0.5 * np.asarray(gravity_nav_mps2) * dt * dt
            u_ecef = R_ecef_nav @ u_nav
            sat_pr, ant_pr = sat_pr - u_ecef, ant_pr - u_ecef
        lever = carried_lever_m(anchor, pred, lever_body_m, u_nav)
        if pr.shape[0]:  # the clock increment since A, per row's constellation, out of the pseudoranges
            pr = pr - SPEED_OF_LIGHT_MPS * (pred.clk_s - anchor.clk_s)[clock_index]
    q = obs.doppler_hz.shape[0] if use_doppler else 0
    v_ant = np.zeros(3)
    if q:
        R = pred.pose.rotation().matrix()
        v_ant = R_ecef_nav @ (np.asarray(pred.v_nav_mps) + R @ cross3(omega_body_radps, lever_body_m))
    return CarriedRows(
        pr_key=obs.sat_id, pr_clock_system=obs.clock_system, pr_m=pr, pr_sigma_m=obs.pr_sigma_m,
        pr_sat_p_ecef_m=sat_pr, pr_antenna_ecef_m=ant_pr,
        # the array itself when whole: CarryBucket.merged then sees the pseudoranges' signals
        d_key=obs.doppler_sat_id if q == obs.doppler_sat_id.shape[0] else obs.doppler_sat_id[:q], doppler_hz=obs.doppler_hz[:q],
        wavelength_m=obs.wavelength_m[:q], d_sat_p_ecef_m=obs.doppler_sat_p_ecef_m[:q],
        d_sat_v_ecef_mps=obs.sat_v_ecef_mps[:q], d_sat_clk_drift_sps=obs.sat_clk_drift_sps[:q],
        d_sigma_mps=obs.doppler_sigma_mps[:q], lever_body_m=lever, antenna_ecef_m=np.asarray(antenna_ecef_m),
        antenna_v_ecef_mps=v_ant, omega_body_radps=np.asarray(omega_body_radps), is_anchor=own)


def carried_lever_m(anchor: EpochState, pred: EpochState, lever_body_m: FloatArray,
                    u_nav_m: FloatArray | None = None) -> FloatArray:
    """l' = R_Aᵀ(p_ant − t_A − u): the predicted antenna seen from the key state's body (m),
    less a displacement ``u_nav_m`` (navigation frame) carried by the satellites instead."""
    R_a = anchor.pose.rotation().matrix()
    p_ant = np.asarray(pred.pose.translation()) + pred.pose.rotation().matrix() @ lever_body_m
    d = p_ant - np.asarray(anchor.pose.translation())
    return R_a.T @ (d if u_nav_m is None else d - u_nav_m)
