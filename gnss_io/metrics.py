"""Every metric of the toolkit in one home (below ``fgo`` and ``evaluation``, which both use them).

- Trajectory accuracy against a reference: horizontal error matched in GPS time
  (:func:`horizontal_errors_m`) and its summary figures (:func:`error_stats_m`).
- Divergence (the definition used everywhere in this toolkit, see docs/fgo.md): a run
  **diverged** when its horizontal error stays above ``DIVERGENCE_THRESHOLD_M`` (30 m) for
  longer than ``DIVERGENCE_MIN_DURATION_S`` (3 s) without interruption, i.e. the estimate
  left the road for several seconds rather than jumped once (:func:`divergence`).
- NLOS classification (:func:`classification_metrics`): over the labelled observations
  (label 0 or 1; rows labelled −1 "no information" are left out), precision / recall / F1
  of both classes, accuracy, balanced accuracy (mean of the two recalls: what a constant
  answer scores 0.5 on, whatever the class ratio), and the mean absolute error of the
  predicted pseudorange error where both a prediction and a labelled error exist.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d
from numpy.typing import NDArray

from gnss_io.interpolation import bracket, lerp_rows
from gnss_io.types import TruthSamples
from plumbing.errors import InputError

__all__ = ["horizontal_errors_m", "HorizontalErrorStats", "error_stats_m", "DIVERGENCE_THRESHOLD_M",
           "DIVERGENCE_MIN_DURATION_S", "Divergence", "divergence", "METRIC_KEYS", "classification_metrics"]

DIVERGENCE_THRESHOLD_M = 30.0
DIVERGENCE_MIN_DURATION_S = 3.0


def horizontal_errors_m(t_gps_s: NDArray, p_ecef_m: NDArray, truth: TruthSamples,
                        *, max_gap_s: float = 1.0) -> NDArray[np.float64]:
    """Horizontal error (m) of each estimate vs the reference, linearly interpolated in GPS time.

    Estimates outside the reference's span, or in a reference gap longer than ``max_gap_s``,
    get NaN. Shape ``(E,)``.
    """
    t_ref = truth.t_gps_s
    idx, frac = bracket(t_ref, t_gps_s)
    t0, t1 = t_ref[idx - 1], t_ref[idx]
    ref = lerp_rows(truth.p_ecef_m, idx, frac)
    near = np.minimum(np.abs(t_gps_s - t0), np.abs(t_gps_s - t1))
    ok = (t_gps_s >= t_ref[0] - 1e-3) & (t_gps_s <= t_ref[-1] + 1e-3) & ((t1 - t0) <= max_gap_s) | (near < 1e-3)
    lat, lon, h = pymap3d.ecef2geodetic(ref[:, 0], ref[:, 1], ref[:, 2])
    d = p_ecef_m - ref
    e, n_, _u = pymap3d.uvw2enu(d[:, 0], d[:, 1], d[:, 2], lat, lon)
    err = np.hypot(e, n_)
    return np.where(ok & np.all(np.isfinite(p_ecef_m), axis=1), err, np.nan)


@dataclass(frozen=True)
class HorizontalErrorStats:
    """Summary of horizontal errors (m) over the epochs that have a reference."""

    h_rmse_m: float
    h_p50_m: float
    h_p95_m: float
    h_max_m: float
    n_matched: int


def error_stats_m(h_err_m: NDArray) -> HorizontalErrorStats:
    """RMSE, median, 95th percentile and maximum of the finite horizontal errors (m)."""
    e = h_err_m[np.isfinite(h_err_m)]
    if e.size == 0:
        nan = float("nan")
        return HorizontalErrorStats(nan, nan, nan, nan, 0)
    return HorizontalErrorStats(float(np.sqrt(np.mean(e**2))), float(np.percentile(e, 50)),
                                float(np.percentile(e, 95)), float(e.max()), int(e.size))


@dataclass(frozen=True)
class Divergence:
    """``diverged``: some excursion above the threshold lasted longer than the minimum duration.
    ``longest_s``: longest such excursion (0 if none); ``total_s``: summed duration of all
    excursions above the threshold (of any length); ``first_s``: seconds from the first epoch
    to the start of the first excursion that counts as divergence (None if none)."""

    diverged: bool
    longest_s: float
    total_s: float
    threshold_m: float
    min_duration_s: float
    first_s: float | None = None


def divergence(t_gps_s: NDArray, h_err_m: NDArray, *, threshold_m: float = DIVERGENCE_THRESHOLD_M,
               min_duration_s: float = DIVERGENCE_MIN_DURATION_S) -> Divergence:
    """Excursions of the horizontal error ``h_err_m`` (E,) above ``threshold_m``.

    An excursion is a run of consecutive epochs above the threshold; its duration runs from
    its first such epoch to the first epoch after it (so one epoch at 1 Hz lasts 1 s).
    Epochs without a reference (NaN) end an excursion.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        above = np.asarray(h_err_m, dtype=np.float64) > threshold_m  # NaN compares False
    if t.size == 0 or not above.any():
        return Divergence(False, 0.0, 0.0, threshold_m, min_duration_s)
    step = np.median(np.diff(t)) if t.size > 1 else 0.0
    edges = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # ends: first epoch after
    t_end = np.where(ends < t.size, t[np.minimum(ends, t.size - 1)], t[-1] + step)
    durations = t_end - t[starts]
    longest = float(durations.max())
    counted = np.flatnonzero(durations > min_duration_s)
    first = float(t[starts[counted[0]]] - t[0]) if counted.size else None
    return Divergence(first is not None, longest, float(durations.sum()), threshold_m, min_duration_s, first)


METRIC_KEYS = ("nlos_precision", "nlos_recall", "nlos_f1", "los_precision", "los_recall", "los_f1", "accuracy",
               "balanced_accuracy", "error_mae_m", "n_obs")


def _safe_div(a: float, b: float) -> float:
    return float(a) / float(b) if b > 0 else 0.0


def classification_metrics(y_true: NDArray, p_nlos: NDArray, *, threshold: float = 0.5,
                           error_true_m: NDArray | None = None,
                           error_pred_m: NDArray | None = None) -> dict[str, float | int | None]:
    """Metrics of :data:`METRIC_KEYS` (plus ``n_nlos``, ``nlos_fraction``, ``threshold``).

    Parameters
    ----------
    y_true : (n,) labels, 1 NLOS, 0 LOS, −1 unknown (ignored).
    p_nlos : (n,) predicted probability of NLOS; predicted NLOS where > ``threshold``.
    error_true_m, error_pred_m : (n,) labelled and predicted pseudorange errors, m;
        ``error_mae_m`` is None when either is missing everywhere.

    A class that is never predicted has precision 0 (scikit-learn's ``zero_division=0``).
    """
    y = np.asarray(y_true)
    p = np.asarray(p_nlos, dtype=np.float64)
    if y.shape != p.shape:
        raise InputError(f"labels {y.shape} and predictions {p.shape} differ in shape")
    lab = y >= 0
    yt = y[lab] == 1
    yp = p[lab] > threshold
    tp = int(np.sum(yt & yp))
    fp = int(np.sum(~yt & yp))
    fn = int(np.sum(yt & ~yp))
    tn = int(np.sum(~yt & ~yp))
    n = tp + fp + fn + tn
    out: dict[str, float | int | None] = {}
    for cls, (t_, f_p, f_n) in {"nlos": (tp, fp, fn), "los": (tn, fn, fp)}.items():
        prec = _safe_div(t_, t_ + f_p)
        rec = _safe_div(t_, t_ + f_n)
        out[f"{cls}_precision"] = prec
        out[f"{cls}_recall"] = rec
        out[f"{cls}_f1"] = _safe_div(2 * t_, 2 * t_ + f_p + f_n)
    out["accuracy"] = _safe_div(tp + tn, n)
    out["balanced_accuracy"] = 0.5 * (out["nlos_recall"] + out["los_recall"])
    mae = None
    if error_true_m is not None and error_pred_m is not None:
        et = np.asarray(error_true_m, dtype=np.float64)
        ep = np.asarray(error_pred_m, dtype=np.float64)
        ok = np.isfinite(et) & np.isfinite(ep)
        if ok.any():
            mae = float(np.mean(np.abs(et[ok] - ep[ok])))
    out["error_mae_m"] = mae
    out["n_obs"] = int(n)
    out["n_nlos"] = int(tp + fn)
    out["nlos_fraction"] = _safe_div(tp + fn, n)
    out["threshold"] = float(threshold)
    return out
