"""Training of the NLOS models (paper Sec. III-C) with a time-block validation split.

:func:`train_model` fits one model kind on a :class:`~gate.features.FeatureSet` and
returns an :class:`~gate.learned.NlosModel` ready for :func:`~gate.learned.save_model`.

Validation: either given (``--val`` logs), or cut from the training logs by
:func:`time_block_split`: each log is divided into blocks of ``block_s`` seconds and a
seeded random ``val_fraction`` of the blocks becomes validation. Whole blocks, never
random rows: neighbouring epochs of one drive are nearly the same sky and street, so a
random-row split would score memorisation. Observations whose feature window reaches
into a block of the other split are dropped from both (a purge of ``window_s``). The
networks keep the weights of the epoch with the lowest validation loss; the classical
models report validation metrics only.

Mixing sources: :func:`row_weights` gives every training row the weight of its log's label
source (:class:`gnss_io.types.LabelSource`, as recorded in ``/labels/nlos``: e.g. real drives
labelled by ``fgo-label`` are ``reference-residual``, the simulator's ``simulator-raytrace``);
the networks weigh their losses by it, SVM and XGBoost take it as ``sample_weight``.
Fine-tuning: ``init`` (a fitted network) makes training start from its weights and keep its
feature scaler; its architecture parameters are kept, the training ones are this run's.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from gnss_io.metrics import classification_metrics
from gate.features import FeatureSet
from gate.learned import NlosModel, make_estimator
from gnss_io.types import LabelSource
from plumbing.errors import InputError

__all__ = ["TrainReport", "time_block_split", "label_source_of", "row_weights", "train_model", "plot_loss_curves"]

logger = logging.getLogger(__name__)


def time_block_split(fs: FeatureSet, *, block_s: float = 60.0, val_fraction: float = 0.15, seed: int = 0,
                     purge_s: float | None = None) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Train and validation row masks ``(M,)`` of ``fs`` by blocks of time (see module doc).

    Every log (``fs.source``) with at least two blocks contributes at least one validation
    block. ``purge_s`` defaults to the features' window.
    """
    if not 0.0 < val_fraction < 1.0:
        raise InputError(f"val_fraction must be in (0, 1), got {val_fraction}")
    if block_s <= 0:
        raise InputError(f"block_s must be > 0, got {block_s}")
    purge = fs.config.window_s if purge_s is None else float(purge_s)
    rng = np.random.default_rng(seed)
    is_val_row = np.zeros(len(fs), dtype=bool)
    keep = np.ones(len(fs), dtype=bool)
    for src in np.unique(fs.source):
        rows = np.flatnonzero(fs.source == src)
        t = fs.t_gps_s[rows]
        t0 = float(t.min())
        block = np.floor((t - t0) / block_s).astype(np.int64)
        n_blocks = int(block.max()) + 1
        if n_blocks < 2:
            continue
        n_val = min(max(1, int(round(val_fraction * n_blocks))), n_blocks - 1)
        val_blocks = np.zeros(n_blocks, dtype=bool)
        val_blocks[rng.choice(n_blocks, n_val, replace=False)] = True
        is_val_row[rows] = val_blocks[block]
        start_block = np.floor((t - purge - t0) / block_s).astype(np.int64)
        start_block = np.clip(start_block, 0, n_blocks - 1)
        keep[rows] = val_blocks[start_block] == val_blocks[block]
    return keep & ~is_val_row, keep & is_val_row


def label_source_of(path: Path) -> LabelSource:
    """The label source recorded in a log's ``/labels/nlos`` (UNKNOWN for logs of an older schema)."""
    from gnss_io.log import read_log

    labels = read_log(Path(path), topics=("labels",)).labels
    if labels is None or len(labels) == 0:
        raise InputError(f"{path}: log has no NLOS labels (/labels/nlos)")
    return LabelSource(labels.source)


def parse_source_weights(items: list[str]) -> dict[LabelSource, float]:
    """``SOURCE=W`` texts (``--source-weight``) -> {LabelSource: weight}; InputError on a bad one."""
    names = ", ".join(s.value for s in LabelSource if s.value)
    out: dict[LabelSource, float] = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            source = LabelSource(key.strip()) if key.strip() else None
            weight = float(value)
        except ValueError:
            source, weight = None, float("nan")
        if not sep or source is None:
            raise InputError(f"--source-weight {item!r}: expected SOURCE=W with SOURCE one of {names}")
        if not np.isfinite(weight) or weight < 0:
            raise InputError(f"--source-weight {item!r}: the weight must be a finite number >= 0")
        if source in out:
            raise InputError(f"--source-weight: {source.value} given twice")
        out[source] = weight
    return out


def row_weights(fs: FeatureSet, log_sources: list[LabelSource],
                weights: dict[LabelSource, float]) -> NDArray[np.float64] | None:
    """Per-row training weight ``(M,)``: the weight of the label source of the row's log.

    ``log_sources[i]`` is the label source of ``fs.sources[i]``; sources without a weight
    weigh 1. None when every weight is 1 (training is then exactly the unweighted one).
    InputError when a weighted source names no training log, or every row weighs 0.
    """
    if len(log_sources) != len(fs.sources):
        raise InputError(f"{len(log_sources)} label sources for {len(fs.sources)} logs")
    present = set(log_sources)
    missing = [s.value for s in weights if s not in present]
    if missing:
        raise InputError(f"--source-weight names {', '.join(missing)}, which labels none of the training logs "
                         f"(they hold {', '.join(sorted(s.value or 'unknown' for s in present))})")
    per_log = np.array([weights.get(s, 1.0) for s in log_sources], dtype=np.float64)
    if np.all(per_log == 1.0):
        return None
    w = per_log[fs.source]
    if not np.any(w[fs.labelled] > 0):
        raise InputError("every labelled training observation has weight 0")
    return w


@dataclass(frozen=True)
class TrainReport:
    """What a training run did: sizes, time, validation metrics, loss history."""

    kind: str
    n_train_obs: int
    n_val_obs: int
    train_nlos_fraction: float
    seconds: float
    val_metrics: dict | None
    history: dict = field(default_factory=dict)
    validation: str = ""


def train_model(kind: str, train: FeatureSet, val: FeatureSet | None = None, *, params: dict | None = None,
                val_fraction: float = 0.15, val_block_s: float = 60.0, seed: int = 0,
                sample_weight: NDArray | None = None, init: NlosModel | None = None, refit_scaler: bool = False,
                progress: Callable[[int, int, dict], None] | None = None) -> tuple[NlosModel, TrainReport]:
    """Fit a model of ``kind`` on ``train`` (validation ``val`` or a time-block split of ``train``).

    ``params`` are the estimator's hyper-parameters (``seed`` is added unless given).
    ``sample_weight`` (M,): per-row weight of ``train`` (:func:`row_weights`). ``init``: a
    network of the same kind to fine-tune (its architecture, its weights as the start, its
    feature scaler unless ``refit_scaler``; ``params`` then set only the training).
    """
    params = dict(params or {})
    params.setdefault("seed", seed)
    if init is not None:
        if init.kind != kind:
            raise InputError(f"--init holds a {init.kind} model, not {kind}")
        if kind not in ("attn_lstm", "lstm"):
            raise InputError(f"--init fine-tunes a network (attn_lstm, lstm); train {kind} afresh on the mixed logs")
        if init.features != train.config:
            raise InputError(f"--init model's features {init.features.to_dict()} differ from the training "
                             f"features {train.config.to_dict()}")
        params = {**init.estimator.get_params(), **params}
    elif refit_scaler:
        raise InputError("refit_scaler applies to fine-tuning (--init) only")
    est = make_estimator(kind, **params)
    if not np.any(train.labelled):
        raise InputError("the training logs have no labelled observations (label 0 or 1)")
    w_train = None if sample_weight is None else np.asarray(sample_weight, dtype=np.float64)
    if w_train is not None and (w_train.shape != (len(train),) or not np.all(np.isfinite(w_train) & (w_train >= 0))):
        raise InputError(f"sample weights must be finite and >= 0, one per training row ({len(train)})")
    if val is None:
        tr_mask, va_mask = time_block_split(train, block_s=val_block_s, val_fraction=val_fraction, seed=seed)
        val_set = train.select(va_mask)
        train_set = train.select(tr_mask)
        w_train = None if w_train is None else w_train[tr_mask]
        scheme = (f"time blocks of {val_block_s:g} s, {val_fraction:.0%} of the blocks of every training log "
                  f"(seed {seed}), purge {train.config.window_s:g} s")
    else:
        train_set, val_set = train, val
        scheme = "separate validation logs"
    if not np.any(train_set.labelled):
        raise InputError("no labelled training observations left after the validation split")
    t0 = time.perf_counter()
    # the networks select their best epoch on the validation set; the classical models ignore it
    kwargs = dict(X_val=val_set.X if len(val_set) else None, y_val=val_set.nlos, groups_val=val_set.group,
                  error_val_m=val_set.pr_error_m)
    if w_train is not None:
        if not np.any(w_train[train_set.labelled] > 0):
            raise InputError("every labelled training observation has weight 0")
        kwargs["sample_weight"] = w_train
    if init is not None:
        kwargs.update(init=init.estimator, refit_scaler=refit_scaler)
    est.fit(train_set.X, train_set.nlos, groups=train_set.group, error_m=train_set.pr_error_m, progress=progress,
            **kwargs)
    seconds = time.perf_counter() - t0
    model = NlosModel(kind, est, train.config, {})
    val_metrics = None
    if len(val_set) and np.any(val_set.labelled):
        p, e = model.predict(val_set)
        val_metrics = classification_metrics(val_set.nlos, p, error_true_m=val_set.pr_error_m, error_pred_m=e)
    lab = train_set.labelled
    report = TrainReport(kind=kind, n_train_obs=int(lab.sum()), n_val_obs=int(np.sum(val_set.labelled)),
                         train_nlos_fraction=float(np.mean(train_set.nlos[lab] == 1)), seconds=seconds,
                         val_metrics=val_metrics, history=dict(getattr(est, "history_", {})), validation=scheme)
    meta = {"training": {
        "sources": [Path(s).name for s in train.sources],
        "validation_sources": [Path(s).name for s in val.sources] if val is not None else [],
        "validation": scheme, "n_train_obs": report.n_train_obs, "n_val_obs": report.n_val_obs,
        "train_nlos_fraction": report.train_nlos_fraction, "seconds": round(seconds, 2), "seed": seed,
        "val_metrics": val_metrics,
    }}
    if w_train is not None:
        meta["training"]["weighted"] = True
    if init is not None:
        meta["training"]["init"] = {"training": init.meta.get("training", {}), "refit_scaler": refit_scaler,
                                    "written_utc": init.meta.get("written_utc")}
    return NlosModel(kind, est, train.config, meta), report


def plot_loss_curves(history: dict, path: Path, *, title: str = "") -> Path:
    """Training and validation loss per epoch (and validation NLOS F1) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=110)
    ep = np.arange(1, len(history.get("train_loss", [])) + 1)
    ax = axes[0]
    for key, style in (("train_loss", "-"), ("val_loss", "-"), ("train_cls", ":"), ("val_cls", ":")):
        v = history.get(key) or []
        if len(v) == len(ep) and len(v):
            ax.plot(ep, v, style, label=key.replace("_", " "))
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (MSE on p(NLOS) + w·L1 on error)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax = axes[1]
    v = history.get("val_f1") or []
    if len(v) == len(ep) and len(v):
        ax.plot(ep, v, "-o", ms=3, label="validation NLOS F1")
    e = history.get("val_err") or []
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation NLOS F1")
    ax.grid(alpha=0.3)
    if len(e) == len(ep) and len(e):
        ax2 = ax.twinx()
        ax2.plot(ep, e, "--", color="tab:red", label="validation L1 error (scaled)")
        ax2.set_ylabel("L1 error / scale", color="tab:red")
    ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(title or "training")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
