"""Rule-based gates: ``passthrough`` (keep everything), ``raim`` (chi-square consistency test
with iterative exclusion) and ``oracle`` (the log's NLOS labels; an upper bound for evaluation).
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from gate.base import GateEpoch, PredictedState, PredictionSource, register_gate
from gnss_io.corrections import geometric_range_m
from plumbing.errors import FgoError
from epochs.types import GateDecision

__all__ = ["PassthroughGate", "RaimGate", "OracleGate", "raim_exclusion"]

logger = logging.getLogger(__name__)

_REFERENCES = ("ls", "predicted")


@register_gate("passthrough")
class PassthroughGate:
    """Keeps every observation (the baseline without gating)."""

    window_s = 0.0
    needs_labels = False

    def decide(self, epoch: GateEpoch, window: Sequence[GateEpoch], predicted: PredictedState) -> GateDecision:
        return GateDecision(keep=np.ones(len(epoch), dtype=bool))


@register_gate("oracle")
class OracleGate:
    """Excludes the observations ``/labels/nlos`` marks NLOS (label 1); keeps LOS and unknown.

    ``p_nlos`` is 1 for NLOS, 0 for LOS and NaN for unknown labels. ``sigma_m`` is the
    labelled pseudorange error magnitude where the labels carry it (floored at
    ``min_sigma_m``), so ``--weighting predicted`` with the oracle shows what a perfect error
    predictor would give.
    """

    window_s = 0.0
    needs_labels = True

    def __init__(self, *, min_sigma_m: float = 0.5):
        self.min_sigma_m = min_sigma_m

    def decide(self, epoch: GateEpoch, window: Sequence[GateEpoch], predicted: PredictedState) -> GateDecision:
        if epoch.nlos_label is None:
            raise FgoError("oracle gate: the log has no /labels/nlos")
        label = np.asarray(epoch.nlos_label)
        p = np.where(label == 1, 1.0, np.where(label == 0, 0.0, np.nan))
        sigma = None
        if epoch.label_pr_error_m is not None and np.any(np.isfinite(epoch.label_pr_error_m)):
            sigma = np.where(np.isfinite(epoch.label_pr_error_m),
                             np.maximum(np.abs(epoch.label_pr_error_m), self.min_sigma_m), np.nan)
        return GateDecision(keep=label != 1, p_nlos=p, sigma_m=sigma)


@register_gate("raim")
class RaimGate:
    """Receiver autonomous integrity monitoring: global test + iterative exclusion.

    Per epoch, a weighted least-squares fix (position + one clock per constellation, weights
    from the noise model's ``pr_sigma_m``) gives residuals r; the test statistic
    T = Σ (r_i/σ_i)² is chi-square with n − 3 − n_sys degrees of freedom when the observations
    are consistent. While T exceeds the (1 − ``p_false_alarm``) quantile, the observation with
    the largest standardized residual r_i / (σ_i·sqrt(1 − h_ii)) is excluded and the fix is
    recomputed. Needs ``min_satellites`` (≥ 5) observations and at least one degree of
    freedom, otherwise everything is kept; it never excludes below ``min_satellites``.

    Parameters
    ----------
    p_false_alarm : probability of rejecting a consistent epoch.
    min_satellites : fewest observations to test, and fewest to keep.
    reference : ``"predicted"`` (default: once the smoother runs, its predicted position
        enters the fix as a prior with ``prediction_sigma_m``: three more degrees of freedom,
        and NLOS-biased geometry cannot drag the reference along) or ``"ls"`` (the snapshot
        fix of the epoch alone, classical RAIM). Before the smoother starts both are "ls".
    prediction_sigma_m : prior sigma per coordinate for ``reference="predicted"`` when the
        prediction carries none.
    sigma_scale : multiplies ``pr_sigma_m`` (the test is only as good as the sigmas).
    """

    window_s = 0.0
    needs_labels = False

    def __init__(self, *, p_false_alarm: float = 1e-3, min_satellites: int = 5, reference: str = "predicted",
                 prediction_sigma_m: float = 5.0, sigma_scale: float = 1.0):
        self.p_false_alarm = p_false_alarm
        self.min_satellites = min_satellites
        self.reference = reference
        self.prediction_sigma_m = prediction_sigma_m
        self.sigma_scale = sigma_scale

    def _check(self) -> None:
        if not 0.0 < float(self.p_false_alarm) < 1.0:
            raise FgoError(f"raim: p_false_alarm must be in (0, 1), got {self.p_false_alarm}")
        if int(self.min_satellites) < 5:
            raise FgoError(f"raim: min_satellites must be >= 5 (detection needs redundancy), got {self.min_satellites}")
        if self.reference not in _REFERENCES:
            raise FgoError(f"raim: reference must be one of {_REFERENCES}, got {self.reference!r}")

    def decide(self, epoch: GateEpoch, window: Sequence[GateEpoch], predicted: PredictedState) -> GateDecision:
        self._check()
        prior_p = prior_sigma = None
        if self.reference == "predicted" and predicted.known and predicted.source is PredictionSource.SMOOTHER:
            prior_p = predicted.p_ecef_m
            prior_sigma = predicted.p_sigma_m if np.isfinite(predicted.p_sigma_m) else self.prediction_sigma_m
        if predicted.known:
            x0 = predicted.p_ecef_m
        elif epoch.spp_solved:
            x0 = epoch.spp_p_ecef_m
        else:
            return GateDecision(keep=np.ones(len(epoch), dtype=bool))
        keep = raim_exclusion(epoch.sat_p_ecef_m, epoch.pr_corrected_m, epoch.pr_sigma_m * float(self.sigma_scale),
                              epoch.clock_system, x0, p_false_alarm=float(self.p_false_alarm),
                              min_satellites=int(self.min_satellites), prior_p_ecef_m=prior_p,
                              prior_sigma_m=prior_sigma)
        return GateDecision(keep=keep)


def raim_exclusion(sat_p_ecef_m: NDArray, pr_corrected_m: NDArray, sigma_m: NDArray, clock_system: NDArray,
                   p0_ecef_m: NDArray, *, p_false_alarm: float = 1e-3, min_satellites: int = 5,
                   prior_p_ecef_m: NDArray | None = None, prior_sigma_m: float | None = None,
                   iterations: int = 4) -> NDArray[np.bool_]:
    """Chi-square fault detection and exclusion for one epoch; returns keep ``(n,)``.

    Parameters
    ----------
    sat_p_ecef_m : (n, 3) satellite positions (transmit time), m.
    pr_corrected_m : (n,) corrected pseudoranges (range + Sagnac + receiver clock), m.
    sigma_m : (n,) pseudorange sigmas, m.
    clock_system : (n,) receiver-clock constellation per row.
    p0_ecef_m : (3,) linearisation start, m (a prediction or the SPP fix).
    prior_p_ecef_m, prior_sigma_m : optional position prior (predicted state), m.

    Notes
    -----
    Gauss-Newton with ``iterations`` steps from ``p0_ecef_m`` per test: a 100 m start error
    leaves < 1 mm after three steps at GNSS ranges. Rows with non-finite inputs are kept
    untouched (not tested).
    """
    n = sat_p_ecef_m.shape[0]
    keep = np.ones(n, dtype=bool)
    active = np.isfinite(pr_corrected_m) & np.isfinite(sigma_m) & np.all(np.isfinite(sat_p_ecef_m), axis=1)
    if active.sum() < min_satellites:
        return keep
    systems = np.unique(clock_system[active])
    threshold_cache: dict[int, float] = {}
    p = np.asarray(p0_ecef_m, dtype=np.float64).copy()
    while True:
        idx = np.flatnonzero(active)
        sys_here = [s for s in systems if np.any(clock_system[idx] == s)]
        n_prior = 3 if prior_p_ecef_m is not None else 0
        dof = idx.size + n_prior - 3 - len(sys_here)
        if dof < 1:
            break
        r, h_diag, p = _wls(sat_p_ecef_m[idx], pr_corrected_m[idx], sigma_m[idx], clock_system[idx], sys_here, p,
                            prior_p_ecef_m, prior_sigma_m, iterations)
        stat = float(np.sum((r / sigma_m[idx]) ** 2))
        if dof not in threshold_cache:
            from scipy.special import chdtri  # here: scipy.special costs ~0.7 s of every gate's start-up

            threshold_cache[dof] = float(chdtri(dof, p_false_alarm))  # P(chi2_dof > x) = p_fa
        if stat <= threshold_cache[dof] or idx.size - 1 < min_satellites:
            break
        standardized = np.abs(r) / (sigma_m[idx] * np.sqrt(np.clip(1.0 - h_diag, 1e-6, None)))
        worst = idx[int(np.argmax(standardized))]
        active[worst] = False
        keep[worst] = False
    return keep


def _wls(sat_p, pr, sigma, clock_system, systems, p, prior_p, prior_sigma, iterations):
    """Weighted LS fix of position + clocks; returns residuals, hat-matrix diagonal, position."""
    n, n_sys = sat_p.shape[0], len(systems)
    onehot = (clock_system[:, None] == np.asarray(systems)[None, :]).astype(np.float64)
    w = 1.0 / sigma**2
    clk = np.zeros(n_sys)
    for _ in range(iterations):
        rng = geometric_range_m(rx_ecef_m=p, sat_ecef_m=sat_p)
        los = (sat_p - p) / np.linalg.norm(sat_p - p, axis=1)[:, None]
        r = pr - rng - onehot @ clk
        H = np.hstack([-los, onehot])
        N = (H * w[:, None]).T @ H
        b = (H * w[:, None]).T @ r
        if prior_p is not None:
            wp = 1.0 / prior_sigma**2
            N[:3, :3] += wp * np.eye(3)
            b[:3] += wp * (prior_p - p)
        try:
            dx = np.linalg.solve(N, b)
        except np.linalg.LinAlgError:
            break
        p = p + dx[:3]
        clk = clk + dx[3:]
    rng = geometric_range_m(rx_ecef_m=p, sat_ecef_m=sat_p)
    los = (sat_p - p) / np.linalg.norm(sat_p - p, axis=1)[:, None]
    r = pr - rng - onehot @ clk
    H = np.hstack([-los, onehot])
    N = (H * w[:, None]).T @ H
    if prior_p is not None:
        N[:3, :3] += np.eye(3) / prior_sigma**2
    try:
        Ninv = np.linalg.inv(N)
    except np.linalg.LinAlgError:
        return r, np.zeros(n), p
    h_diag = np.einsum("ij,jk,ik->i", H, Ninv, H) * w
    return r, h_diag, p
