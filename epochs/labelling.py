"""NLOS labels and pseudorange errors from a reference trajectory (``fgo-label``; docs/gates.md,
"Labels from a reference trajectory").

The paper's residual-threshold rule without its 3D map. Per observation ``i`` of epoch ``k``
(clock group ``g``: one per constellation letter)::

    raw_i   = ρ_corr,i − geometric_range_m(rx_ecef_m=p_ref,k, sat_ecef_m=p_sat,i)
    error_i = raw_i − c·dt_rx,k − isb_g

``ρ_corr`` is the corrected pseudorange of the single-point solution (ρ + c·dt_sat − I − T,
:attr:`gnss_io.spp.SppSolution.pr_corrected_m`), ``p_ref`` the reference antenna position at the
epoch (``/ground_truth`` with the lever arm, or a static point). The receiver clock ``c·dt_rx``
(m) and the inter-system biases ``isb_g`` (m, constant over the log) are estimated so that NLOS
signals cannot pull them: NLOS delays are positive and large, so per epoch the clock is the
centre of the *densest* window of residuals of the trusted satellites (high elevation, high
C/N0), the lowest such window on a tie; those per-epoch estimates are then fitted over time by
a robust (bisquare-weighted) local line within segments between clock jumps (a receiver clock
drifts smoothly; u-blox receivers jump by whole milliseconds). One refinement re-estimates the
clock from the satellites the first pass calls line of sight.

Label: NLOS (1) where ``error ≥ nlos_above_m`` (and ≥ ``nlos_sigma_factor``·σ_rx where that
option is on), LOS (0) where ``|error| ≤ los_below_m``, no
information (−1) between, below ``elevation_mask_deg``, without a reference or without a clock.

:func:`label_residuals` is the kernel (plain arrays, vectorised); :func:`label_log` is the one
adapter from a :class:`~gnss_io.types.GnssLog` (single-point solution, reference antenna).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gnss_io.corrections import elevation_azimuth_rad, geometric_range_m
from gnss_io.obs_model import clock_system
from gnss_io.precise import orbit_source
from gnss_io.reference import reference_antenna_ecef_m, truth_point
from gnss_io.spp import SppConfig, solve_spp
from gnss_io.types import GnssLog, LabelSource, NlosLabels, TruthSamples
from plumbing.errors import InputError

__all__ = ["LabelConfig", "ClockFit", "ResidualLabels", "label_residuals", "label_log"]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: share of errors below −los_below_m above which the reference is called suspect (2-3 % on the
#: simulated drives, 1 % at the surveyed Hong Kong point, 5 % on the Berlin drive; 28 % on the
#: walk, whose RTK reference sits ~12 m from every single-point fix: a base at an approximate position)
MAX_NEGATIVE_SHARE = 0.10


@dataclass(frozen=True)
class LabelConfig:
    """Settings of the reference-residual labeller (defaults justified in docs/gates.md).

    nlos_above_m : error (m) at or above which an observation is NLOS.
    los_below_m : |error| (m) at or below which it is LOS; between the two: no information.
    elevation_mask_deg : below it (seen from the reference) no label: the atmosphere models'
        errors there reach the LOS threshold.
    trust_elevation_deg, trust_cn0_dbhz : the satellites the clock is estimated from.
    mode_window_m : width (m) of the window whose densest placement gives an epoch's clock.
    min_trusted : trusted satellites an epoch needs for a clock estimate of its own.
    smooth_half_window_s : half width (s) of the robust local-line fit of the clock over time.
    min_support : per-epoch estimates within the half window a fitted clock needs.
    jump_m : a step of the per-epoch clock larger than this (m, beyond the drift) starts a
        new segment (u-blox millisecond jumps: 299.8 km).
    nlos_sigma_factor : where the receiver reports a pseudorange standard deviation σ (m; u-blox
        prStdev), NLOS needs error ≥ max(nlos_above_m, nlos_sigma_factor·σ): an error within a
        few of the receiver's own σ is no evidence of a reflection (0: off, the default; measured
        in docs/gates.md).
    """

    nlos_above_m: float = 5.0
    los_below_m: float = 3.0
    elevation_mask_deg: float = 10.0
    trust_elevation_deg: float = 25.0
    trust_cn0_dbhz: float = 35.0
    mode_window_m: float = 4.0
    min_trusted: int = 3
    smooth_half_window_s: float = 3.0
    min_support: int = 3
    jump_m: float = 150.0
    nlos_sigma_factor: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.nlos_above_m) and np.isfinite(self.los_below_m)):
            raise InputError("label thresholds must be finite numbers")
        if not 0.0 < self.los_below_m <= self.nlos_above_m:
            raise InputError(f"label thresholds: need 0 < los_below_m ({self.los_below_m:g}) <= nlos_above_m "
                             f"({self.nlos_above_m:g}) (--los-below-m, --nlos-above-m)")
        if not (np.isfinite(self.nlos_sigma_factor) and self.nlos_sigma_factor >= 0.0):
            raise InputError(f"nlos_sigma_factor must be a finite number >= 0, not {self.nlos_sigma_factor:g} "
                             "(--nlos-sigma-factor)")


@dataclass(frozen=True)
class ClockFit:
    """The estimated receiver clock of a log.

    clock_m : (E,) common receiver clock c·dt_rx per epoch, m (NaN: unknown).
    groups : (G,) clock-group letters (constellations); isb_m : (G,) their biases, m, relative
        to the group with the most trusted observations (0 there; NaN: never estimable).
    scatter_m : robust scatter (1.4826·MAD, m) of the per-epoch estimates about the fit.
    n_jumps : clock jumps found (segment starts after the first).
    epochs_with_clock : epochs with a fitted clock.
    """

    clock_m: FloatArray
    groups: NDArray[np.str_]
    isb_m: FloatArray
    scatter_m: float
    n_jumps: int
    epochs_with_clock: int


@dataclass(frozen=True)
class ResidualLabels:
    """Per observation (N,): ``error_m`` (NaN: unknown), ``nlos`` (1, 0, −1); and the clock fit.

    ``negative_share``: share of the known errors below −``los_below_m``. Reflections only
    lengthen a path, so only noise and multipath make an error negative: a few % (2-3 % on the
    simulated drives); far more means a reference that is off by metres (see :func:`label_log`).
    """

    error_m: FloatArray
    nlos: NDArray[np.int8]
    clock: ClockFit
    negative_share: float


# --------------------------------------------------------------------------- kernel

def label_residuals(*, epoch_index: NDArray, t_epoch_gps_s: NDArray, raw_residual_m: NDArray,
                    group: NDArray, el_rad: NDArray, cn0_dbhz: NDArray, pr_std_m: NDArray | None = None,
                    config: LabelConfig = LabelConfig()) -> ResidualLabels:
    """Labels and errors from raw residuals (pure; inputs are not modified).

    Parameters
    ----------
    epoch_index : (N,) epoch of each observation, ``0 .. E-1``.
    t_epoch_gps_s : (E,) epoch times, GPS s, increasing.
    raw_residual_m : (N,) corrected pseudorange minus the geometric range (with Sagnac) from the
        reference antenna, m; NaN where unknown (no satellite state, no reference).
    group : (N,) clock group of each observation (constellation letter).
    el_rad : (N,) elevation seen from the reference, rad. cn0_dbhz : (N,) C/N0, dB-Hz.
    pr_std_m : (N,) the receiver's pseudorange standard deviation, m (NaN: not reported); used
        only with ``config.nlos_sigma_factor`` > 0.
    """
    ep = np.asarray(epoch_index, dtype=np.int64)
    t = np.asarray(t_epoch_gps_s, dtype=np.float64)
    raw = np.asarray(raw_residual_m, dtype=np.float64)
    el = np.asarray(el_rad, dtype=np.float64)
    cn0 = np.nan_to_num(np.asarray(cn0_dbhz, dtype=np.float64), nan=0.0)
    n_ep = t.shape[0]
    groups, gi = np.unique(np.asarray(group).astype(str), return_inverse=True)
    usable = np.isfinite(raw) & np.isfinite(el) & (el >= np.deg2rad(config.elevation_mask_deg))
    trusted = usable & (el >= np.deg2rad(config.trust_elevation_deg)) & (cn0 >= config.trust_cn0_dbhz)

    # Inter-system biases: a first clock from the main group (most trusted observations) alone,
    # then each group's bias as the densest window of its residuals over the whole log (NLOS
    # delays spread out, line-of-sight residuals pile up at the bias).
    main = int(np.argmax(np.bincount(gi[trusted], minlength=groups.size))) if trusted.any() else 0
    clock_main, _ = _fit_clock(t, _densest_centre(ep, raw, trusted & (gi == main), n_ep, config.mode_window_m,
                                                  min_count=config.min_trusted), config)
    rel = raw - clock_main[ep]
    isb = _densest_centre(gi, rel, trusted & np.isfinite(rel), groups.size, config.mode_window_m)
    isb[main] = 0.0
    # observations of a group without a bias cannot be labelled; every group serves the clock
    res = raw - isb[gi]
    trusted &= np.isfinite(res)
    clock, fit = _fit_clock(t, _densest_centre(ep, res, trusted, n_ep, config.mode_window_m,
                                               min_count=config.min_trusted), config)
    # Refinement: the clock and the biases again from the observations the first pass calls LOS
    # (of any elevation and C/N0), which fixes epochs whose trusted set was NLOS-heavy.
    err = res - clock[ep]
    los = usable & np.isfinite(err) & (np.abs(err) <= config.los_below_m)
    shift = _group_median(gi, err, los, groups.size, min_count=10)  # a bias needs a few LOS signals to move
    shift[main] = 0.0
    isb = isb + np.nan_to_num(shift)
    res = raw - isb[gi]
    err = res - clock[ep]
    los = usable & np.isfinite(err) & (np.abs(err) <= config.los_below_m)
    per_epoch = _group_median(ep, res, los, n_ep, min_count=config.min_trusted)
    clock, fit = _fit_clock(t, per_epoch, config)

    error = np.where(usable, raw - isb[gi] - clock[ep], np.nan)
    nlos = np.full(raw.shape, -1, dtype=np.int8)
    nlos[np.abs(error) <= config.los_below_m] = 0
    nlos_at = np.full(raw.shape, config.nlos_above_m)
    if pr_std_m is not None and config.nlos_sigma_factor > 0:
        nlos_at = np.fmax(nlos_at, config.nlos_sigma_factor * np.asarray(pr_std_m, dtype=np.float64))
    nlos[error >= nlos_at] = 1
    known = np.isfinite(error)
    negative = float(np.mean(error[known] < -config.los_below_m)) if known.any() else float("nan")
    return ResidualLabels(error, nlos, ClockFit(clock, groups, isb, *fit), negative)


def _runs(key: NDArray, values: NDArray, mask: NDArray) -> tuple[NDArray, FloatArray, NDArray, NDArray]:
    """The masked (key, value) pairs sorted by key, then value: keys (M,), values (M,), start
    (R,) and length (R,) of each key's run."""
    k, v = key[mask], values[mask]
    order = np.lexsort((v, k))
    k, v = k[order], v[order]
    start = np.flatnonzero(np.concatenate([[True], k[1:] != k[:-1]])) if k.size else np.zeros(0, dtype=np.int64)
    return k, v, start, np.diff(np.concatenate([start, [k.size]]))


def _densest_centre(key: NDArray, values: NDArray, mask: NDArray, n_keys: int, width_m: float,
                    *, min_count: int = 1) -> FloatArray:
    """(n_keys,) mean of the values inside the placement of a ``width_m`` window that holds the
    most masked values of each key (the lowest placement on a tie: NLOS delays are positive);
    NaN for keys with fewer than ``min_count`` values. O(N log N): sorted runs, no padding."""
    out = np.full(n_keys, np.nan)
    k, v, start, length = _runs(key, values, mask)
    if k.size == 0:
        return out
    # within a run, sorted by value: the window starting at value i holds i .. end_i - 1
    shift = (np.abs(v).max() + 2.0 * width_m + 1.0) * 2.0
    flat = k * shift + v
    run = np.repeat(np.arange(start.size), length)
    end = np.minimum(np.searchsorted(flat, flat + width_m, side="right"), (start + length)[run])
    held = end - np.arange(k.size)
    most = np.maximum.reduceat(held, start)
    # the first (lowest) start reaching the maximum, per run
    is_best = held == most[run]
    best = np.full(start.size, k.size)
    np.minimum.at(best, run[is_best], np.flatnonzero(is_best))
    csum = np.concatenate([[0.0], np.cumsum(v)])
    centre = (csum[best + most] - csum[best]) / most
    out[k[start]] = np.where(length >= min_count, centre, np.nan)
    return out


def _group_median(key: NDArray, values: NDArray, mask: NDArray, n_keys: int, *, min_count: int) -> FloatArray:
    """(n_keys,) median of the masked values of each key; NaN with fewer than ``min_count``."""
    out = np.full(n_keys, np.nan)
    k, v, start, length = _runs(key, values, mask)
    ok = length >= max(min_count, 1)
    lo, hi = start + (length - 1) // 2, start + length // 2
    out[k[start[ok]]] = 0.5 * (v[lo[ok]] + v[hi[ok]])
    return out


def _fit_clock(t: FloatArray, per_epoch_m: FloatArray, config: LabelConfig) -> tuple[FloatArray, tuple]:
    """Robust local-line fit of the per-epoch clock estimates over time, within jump-free
    segments. Returns the fitted clock (E,) (NaN without support) and (scatter_m, n_jumps,
    epochs_with_clock)."""
    n_ep = t.size
    have = np.flatnonzero(np.isfinite(per_epoch_m))
    if have.size < config.min_support:
        return np.full(n_ep, np.nan), (float("nan"), 0, 0)
    # Jumps: a step between consecutive estimates beyond the drift (the median rate) by more
    # than jump_m that the next estimate confirms (a single wrong epoch is two opposite steps).
    tv, cv = t[have], per_epoch_m[have]
    rate = np.median(np.diff(cv) / np.maximum(np.diff(tv), 1e-9)) if have.size > 1 else 0.0
    detrended = cv - rate * (tv - tv[0])
    step = np.diff(detrended)
    big = np.abs(step) > config.jump_m
    confirmed = big.copy()
    confirmed[:-1] &= np.abs(detrended[2:] - detrended[:-2]) > config.jump_m
    seg_have = np.concatenate([[0], np.cumsum(confirmed)])
    n_jumps = int(seg_have[-1])
    # every epoch belongs to the segment of the latest estimate at or before it
    pos = np.searchsorted(have, np.arange(n_ep), side="right") - 1
    seg = np.where(pos >= 0, seg_have[np.maximum(pos, 0)], 0)
    seg_est = np.full(n_ep, -1)
    seg_est[have] = seg_have
    # neighbour table: epochs within the half window, (E, W)
    h = config.smooth_half_window_s
    lo = np.searchsorted(t, t - h, side="left")
    hi = np.searchsorted(t, t + h, side="right")
    width = int((hi - lo).max())
    nb = lo[:, None] + np.arange(width)[None, :]
    valid = nb < hi[:, None]
    nb = np.minimum(nb, n_ep - 1)
    valid &= np.isfinite(per_epoch_m[nb]) & (seg_est[nb] == seg[:, None])
    dt = np.where(valid, t[nb] - t[:, None], 0.0)
    y = np.where(valid, per_epoch_m[nb], 0.0)
    kernel = np.where(valid, (1.0 - np.clip(np.abs(dt) / (h * 1.0001), 0.0, 1.0) ** 3) ** 3, 0.0)
    robust = np.ones(n_ep)
    fit = np.full(n_ep, np.nan)
    scatter = float("nan")
    for _ in range(4):
        w = kernel * robust[nb]
        fit = _weighted_line_at_zero(dt, y, w)
        support = (w > 0).sum(axis=1)
        fit = np.where(support >= config.min_support, fit, np.nan)
        u = per_epoch_m - fit
        ok = np.isfinite(u)
        if not ok.any():
            break
        scatter = float(max(1.4826 * np.median(np.abs(u[ok])), 0.05))
        z = np.where(ok, u / (6.0 * scatter), 1.0)
        robust = np.where(np.abs(z) < 1.0, (1.0 - z**2) ** 2, 0.0)
    return fit, (scatter, n_jumps, int(np.isfinite(fit).sum()))


def _weighted_line_at_zero(dt: FloatArray, y: FloatArray, w: FloatArray) -> FloatArray:
    """Value at dt = 0 of the weighted least-squares line through (dt, y) per row (E, W); the
    weighted mean where a row's points do not fix a slope."""
    sw = w.sum(axis=1)
    swx, swy = (w * dt).sum(axis=1), (w * y).sum(axis=1)
    swxx, swxy = (w * dt * dt).sum(axis=1), (w * dt * y).sum(axis=1)
    det = sw * swxx - swx**2
    safe_sw = np.where(sw > 0, sw, 1.0)
    mean = np.where(sw > 0, swy / safe_sw, np.nan)
    line_ok = det > 1e-9 * np.maximum(sw * swxx, 1e-300)
    intercept = (swxx * swy - swx * swxy) / np.where(line_ok, det, 1.0)
    return np.where(line_ok, intercept, mean)


# --------------------------------------------------------------------------- log adapter

def label_log(log: GnssLog, *, config: LabelConfig = LabelConfig(), reference: TruthSamples | None = None,
              name: str = "log") -> tuple[ResidualLabels, NlosLabels]:
    """Label every single-point candidate observation of ``log`` from its reference trajectory.

    ``reference`` (e.g. a static point from ``--truth-static``) replaces the log's
    ``/ground_truth``; it describes the antenna. The log's own reference is the antenna or, for
    simulated logs, the body origin (the lever arm of ``LogInfo.mounting`` is applied). Returns
    the per-observation result (aligned with ``log.obs``) and the labels to store
    (candidate rows only, source ``reference-residual``).

    Raises
    ------
    InputError
        No reference at all, or a reference that covers none of the epochs.
    """
    truth, lever = reference, None
    if truth is None:
        truth = log.truth
        if truth is None or len(truth) == 0:
            raise InputError(f"{name}: no reference trajectory (/ground_truth): labels from residuals need a "
                             "reference with centimetre-to-decimetre accuracy; give --truth-static LAT,LON,H for a "
                             "static receiver at a surveyed point")
        if truth_point(log) == "body" and log.info.mounting is not None:
            lever = np.asarray(log.info.mounting.lever_body_m, dtype=np.float64)
    obs = log.obs
    p_ref = reference_antenna_ecef_m(truth, obs.epoch_t_gps_s, lever_body_m=lever)
    covered = np.all(np.isfinite(p_ref), axis=1)
    if not covered.any():
        raise InputError(f"{name}: the reference trajectory covers none of the {obs.n_epochs} observation epochs")
    if not covered.all():
        logger.warning("%s: %d of %d epochs lie outside the reference trajectory: their labels are unknown", name,
                       int((~covered).sum()), obs.n_epochs)
    sol = solve_spp(obs, orbit_source(log, name=name), log.iono, SppConfig(elevation_mask_deg=0.0))
    ep = obs.epoch_index
    rx = p_ref[ep]
    cand = np.isfinite(sol.pr_corrected_m) & covered[ep]
    raw = np.full(obs.n_obs, np.nan)
    el = np.full(obs.n_obs, np.nan)
    raw[cand] = sol.pr_corrected_m[cand] - geometric_range_m(rx_ecef_m=rx[cand], sat_ecef_m=sol.sat_p_ecef_m[cand])
    el[cand] = elevation_azimuth_rad(rx_ecef_m=rx[cand], sat_ecef_m=sol.sat_p_ecef_m[cand])[0]
    result = label_residuals(epoch_index=ep, t_epoch_gps_s=obs.epoch_t_gps_s, raw_residual_m=raw,
                             group=clock_system(obs.system), el_rad=el, cn0_dbhz=obs.cn0_dbhz,
                             pr_std_m=obs.pr_std_m, config=config)
    if result.negative_share > MAX_NEGATIVE_SHARE:
        logger.warning("%s: %.0f %% of the pseudorange errors are below -%g m (NLOS only adds delay): the reference "
                       "is probably off by metres (an RTK base at an approximate position, a wrong height datum, a "
                       "time offset); these labels are not usable", name, 100 * result.negative_share,
                       config.los_below_m)
    rows = np.flatnonzero(cand)
    labels = NlosLabels(t_gps_s=obs.epoch_t_gps_s[ep[rows]], sat_id=obs.sat_id[rows], signal=obs.signal[rows],
                        nlos=result.nlos[rows], pr_error_m=result.error_m[rows],
                        source=LabelSource.REFERENCE_RESIDUAL)
    return result, labels
