"""Evaluation of NLOS models: scoring a model, the paper's table layout, permutation importance.

The metrics are :func:`gnss_io.metrics.classification_metrics` (precision / recall / F1 of
both classes, accuracy, balanced accuracy, error MAE over the labelled observations).

:func:`metrics_table` writes the paper's Tables II–V layout (one LOS and one NLOS row per
model, accuracy per model) as Markdown, with balanced accuracy and the number of
observations added.

:func:`permutation_importance`: the drop of a score (default balanced accuracy) when one
feature is shuffled across observations (its whole time series moves with the row), as in
the paper's Fig. 5.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from gate.features import FEATURE_NAMES, FeatureSet
from gnss_io.metrics import classification_metrics
from plumbing.errors import InputError

__all__ = ["evaluate_model", "metrics_table", "permutation_importance",
           "plot_importance", "EvalResult", "log_features_job"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvalResult:
    """Metrics of one model on one feature set, with the per-observation predictions."""

    metrics: dict
    p_nlos: NDArray[np.float64]
    error_m: NDArray[np.float64] | None


def log_features_job(path: Path, config, cache_dir: Path | None, use_cache: bool, require_labels: bool) -> FeatureSet:
    """:func:`gate.features.log_features` with positional arguments: one job of ``fgo-eval``'s
    worker pool (module level, so worker processes and Ray tasks can run it)."""
    from gate.features import log_features

    return log_features(Path(path), config, cache_dir=cache_dir, use_cache=use_cache, require_labels=require_labels)


def evaluate_model(model, fs: FeatureSet, *, threshold: float = 0.5) -> EvalResult:
    """Predict every observation of ``fs`` with an :class:`~gate.learned.NlosModel` and score it."""
    if not np.any(fs.labelled):
        raise InputError("no labelled observations (label 0 or 1) to evaluate on")
    p, e = model.predict(fs)
    m = classification_metrics(fs.nlos, p, threshold=threshold, error_true_m=fs.pr_error_m, error_pred_m=e)
    return EvalResult(m, p, e)


def metrics_table(rows: Sequence[tuple[str, dict]], *, title: str | None = None, digits: int = 3) -> str:
    """Markdown table in the paper's layout: per model a LOS and an NLOS row (``digits``
    decimals; the paper prints two, which hides the differences on simulated data)."""
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines += ["| Model | | Precision | Recall | F1-Score | Acc. | Bal. acc. | n obs |",
              "|---|---|---:|---:|---:|---:|---:|---:|"]
    d = int(digits)
    for name, m in rows:
        lines.append(f"| {name} | LOS | {m['los_precision']:.{d}f} | {m['los_recall']:.{d}f} | {m['los_f1']:.{d}f} | "
                     f"{m['accuracy']:.{d}f} | {m['balanced_accuracy']:.{d}f} | {m['n_obs']} |")
        lines.append(f"| | NLOS | {m['nlos_precision']:.{d}f} | {m['nlos_recall']:.{d}f} | {m['nlos_f1']:.{d}f} "
                     f"| | | |")
    return "\n".join(lines) + "\n"


def permutation_importance(model, fs: FeatureSet, *, n_repeats: int = 3, seed: int = 0,
                           score: str = "balanced_accuracy", threshold: float = 0.5) -> dict[str, dict[str, float]]:
    """Score drop when each feature is shuffled across the labelled observations.

    Returns ``{feature: {"mean": drop, "std": spread}}`` over ``n_repeats`` shuffles
    (seeded), for the features of :data:`~gate.features.FEATURE_NAMES`.
    """
    sub = fs.select(fs.labelled)
    if len(sub) == 0:
        raise InputError("no labelled observations for permutation importance")
    base = classification_metrics(sub.nlos, model.predict(sub)[0], threshold=threshold)[score]
    rng = np.random.default_rng(seed)
    out: dict[str, dict[str, float]] = {}
    for j, name in enumerate(FEATURE_NAMES):
        drops = []
        for _ in range(n_repeats):
            X = sub.X.copy()
            X[:, :, j] = sub.X[rng.permutation(len(sub)), :, j]
            shuffled = FeatureSet(X, sub.step_valid, sub.group, sub.t_gps_s, sub.sat_id, sub.nlos, sub.pr_error_m,
                                  sub.source, sub.sources, sub.config)
            drops.append(base - classification_metrics(sub.nlos, model.predict(shuffled)[0],
                                                       threshold=threshold)[score])
        out[name] = {"mean": float(np.mean(drops)), "std": float(np.std(drops))}
    return out


def plot_importance(importance: dict[str, dict[str, float]], path: Path, *, title: str = "",
                    score: str = "balanced accuracy") -> Path:
    """Bar chart of :func:`permutation_importance` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(importance)
    mean = [importance[k]["mean"] for k in names]
    std = [importance[k]["std"] for k in names]
    fig, ax = plt.subplots(figsize=(5.5, 3.2), dpi=120)
    ax.bar(names, mean, yerr=std, color="tab:blue", capsize=3)
    ax.set_ylabel(f"drop of {score}")
    ax.set_title(title or "feature permutation importance")
    ax.tick_params(axis="x", rotation=20)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
