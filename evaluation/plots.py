"""Figures of ``fgo-compare`` and ``fgo-report`` (matplotlib, Agg backend, PNG).

Every function takes plain arrays, writes one PNG and returns its path; nothing is shown.
A gate keeps its colour in every figure (:func:`gate_color`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "GATE_COLORS",
    "gate_color",
    "plot_error_over_time",
    "plot_error_cdf",
    "plot_importance_grouped",
    "plot_error_prediction",
    "plot_paper_comparison",
]

logger = logging.getLogger(__name__)

GATE_COLORS = {
    "passthrough": "#7f7f7f", "raim": "#ff7f0e", "svm": "#2ca02c", "svm_balanced": "#98df8a",
    "xgboost": "#9467bd", "lstm": "#1f77b4", "attn_lstm": "#d62728", "oracle": "#111111",
}
_CYCLE = ("#8c564b", "#e377c2", "#bcbd22", "#17becf", "#aec7e8", "#ffbb78")

#: One series: (label, time since the first epoch s (E,), horizontal error m (E,)).
Series = tuple[str, NDArray, NDArray]


def gate_color(label: str, index: int = 0) -> str:
    """Colour of a gate: by its registry name (the label's first word), else from a cycle."""
    base = label.split()[0].split("(")[0].strip().lower() if label else ""
    if base in GATE_COLORS:
        return GATE_COLORS[base]
    for name, c in GATE_COLORS.items():
        if base.startswith(name):
            return c
    return _CYCLE[index % len(_CYCLE)]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path, *, suptitle: str = "") -> Path:
    """Lay out, write and close ``fig``; returns ``path``."""
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)


def _style(label: str) -> str:
    return "--" if "shipped" in label or "oracle" in label else "-"


def plot_error_over_time(series: Sequence[Series], path: Path, *, title: str = "",
                         threshold_m: float | None = 30.0) -> Path:
    """Horizontal error over time, one line per gate (log scale), the divergence threshold dashed."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 3.6), dpi=120)
    any_data = False
    for i, (label, t_s, err_m) in enumerate(series):
        e = np.asarray(err_m, dtype=np.float64)
        if not np.any(np.isfinite(e)):
            continue
        any_data = True
        ax.plot(t_s, np.maximum(e, 1e-2), _style(label), lw=1.1, color=gate_color(label, i), label=label)
    if threshold_m is not None:
        ax.axhline(threshold_m, color="k", lw=0.8, ls=":", label=f"{threshold_m:g} m (divergence)")
    if any_data:
        ax.set_yscale("log")
    else:
        ax.text(0.5, 0.5, "no reference trajectory in the log", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("time since first epoch (s)")
    ax.set_ylabel("horizontal error (m)")
    ax.set_title(title or "horizontal error per gate")
    ax.grid(alpha=0.3, which="both")
    if any_data:
        ax.legend(fontsize=7, ncol=4, loc="upper left")
    return _save(plt, fig, path)


def plot_error_cdf(series: Sequence[Series], path: Path, *, title: str = "") -> Path:
    """Empirical CDF of the horizontal error per gate (epochs with a reference)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 3.8), dpi=120)
    any_data = False
    for i, (label, _t, err_m) in enumerate(series):
        e = np.sort(np.asarray(err_m, dtype=np.float64)[np.isfinite(err_m)])
        if e.size == 0:
            continue
        any_data = True
        ax.step(np.maximum(e, 1e-2), np.arange(1, e.size + 1) / e.size, _style(label), where="post", lw=1.2,
                color=gate_color(label, i), label=label)
    if any_data:
        ax.set_xscale("log")
        ax.legend(fontsize=7, loc="lower right")
    else:
        ax.text(0.5, 0.5, "no reference trajectory in the log", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("horizontal error (m)")
    ax.set_ylabel("share of epochs")
    ax.set_ylim(0, 1.0)
    ax.set_title(title or "CDF of horizontal error")
    ax.grid(alpha=0.3, which="both")
    return _save(plt, fig, path)


def plot_importance_grouped(importance: Mapping[str, Mapping[str, Mapping[str, float]]], path: Path, *,
                            title: str = "", score: str = "balanced accuracy") -> Path:
    """Permutation importance of several models side by side (paper Fig. 6).

    ``importance``: model label -> feature -> {"mean", "std"} (as
    :func:`gate.evaluate.permutation_importance` returns).
    """
    plt = _pyplot()
    models = list(importance)
    features = list(next(iter(importance.values()))) if models else []
    fig, ax = plt.subplots(figsize=(7.0, 3.4), dpi=120)
    width = 0.8 / max(len(models), 1)
    x = np.arange(len(features))
    for i, m in enumerate(models):
        mean = [importance[m][f]["mean"] for f in features]
        std = [importance[m][f]["std"] for f in features]
        ax.bar(x + (i - (len(models) - 1) / 2) * width, mean, width, yerr=std, capsize=2, label=m,
               color=gate_color(m, i))
    ax.set_xticks(x, features)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_ylabel(f"drop of {score}")
    ax.set_title(title or "feature permutation importance")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(plt, fig, path)


def plot_error_prediction(series: Sequence[tuple[str, NDArray, NDArray]], path: Path, *, title: str = "",
                          max_points: int = 4000, seed: int = 0) -> Path:
    """Predicted against labelled pseudorange error per model (paper Fig. 5), one panel each.

    ``series``: (label, true error m (n,), predicted error m (n,)); at most ``max_points``
    (seeded subsample) are drawn per panel.
    """
    plt = _pyplot()
    n = max(len(series), 1)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n, 3.4), dpi=120, squeeze=False)
    rng = np.random.default_rng(seed)
    for ax, (label, e_true, e_pred) in zip(axes[0], series):
        e_true = np.asarray(e_true, dtype=np.float64)
        e_pred = np.asarray(e_pred, dtype=np.float64)
        ok = np.flatnonzero(np.isfinite(e_true) & np.isfinite(e_pred))
        if ok.size > max_points:
            ok = np.sort(rng.choice(ok, max_points, replace=False))
        ax.scatter(e_true[ok], e_pred[ok], s=3, alpha=0.35, color=gate_color(label), lw=0)
        if ok.size:
            lo, hi = float(min(e_true[ok].min(), e_pred[ok].min())), float(max(e_true[ok].max(), e_pred[ok].max()))
            ax.plot([lo, hi], [lo, hi], "k:", lw=0.8)
            mae = float(np.mean(np.abs(e_true[ok] - e_pred[ok])))
            ax.set_title(f"{label}: MAE {mae:.2f} m", fontsize=9)
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_xlabel("labelled pseudorange error (m)")
        ax.set_ylabel("predicted (m)")
        ax.grid(alpha=0.3)
    return _save(plt, fig, path, suptitle=title)


def plot_paper_comparison(rows: Sequence[tuple[str, Mapping[str, float], Mapping[str, float] | None]], path: Path,
                          *, title: str = "", keys: Sequence[str] = ("nlos_precision", "nlos_recall", "nlos_f1",
                                                                     "accuracy")) -> Path:
    """Bars of our metrics next to the paper's (hatched) per model.

    ``rows``: (model label, our metrics, the paper's metrics or None) with the ``keys``.
    """
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(keys), figsize=(2.6 * len(keys), 3.0), dpi=120, sharey=True, squeeze=False)
    x = np.arange(len(rows))
    for ax, k in zip(axes[0], keys):
        ours = [float(m.get(k, np.nan)) for _, m, _ in rows]
        paper = [float(p.get(k, np.nan)) if p else np.nan for _, _, p in rows]
        colors = [gate_color(lbl, i) for i, (lbl, _, _) in enumerate(rows)]
        ax.bar(x - 0.2, ours, 0.4, color=colors, label="this toolkit")
        ax.bar(x + 0.2, paper, 0.4, color=colors, alpha=0.45, hatch="//", label="paper")
        ax.set_xticks(x, [r[0] for r in rows], rotation=35, ha="right", fontsize=7)
        ax.set_title(k.replace("_", " "), fontsize=9)
        ax.set_ylim(0, 1.05)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="lower left")
    return _save(plt, fig, path, suptitle=title)
