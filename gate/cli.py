"""``fgo-train`` and ``fgo-eval``: parse arguments, call :mod:`gate.train` / :mod:`gate.evaluate`.

Console scripts (pyproject): ``fgo-train = "gate.cli:train_main"``,
``fgo-eval = "gate.cli:eval_main"``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from plumbing.cli_support import cli_main
from plumbing.cli_types import FgoArgumentParser, float_in, int_in, positive_float
from plumbing.errors import InputError

__all__ = ["train_main", "eval_main", "build_train_parser", "build_eval_parser"]

logger = logging.getLogger(__name__)

_KINDS = ("attn_lstm", "lstm", "svm", "xgboost")

_TRAIN_EXAMPLES = """\
examples:
  # 3 h of simulated high-rise driving at 1 Hz (18 drives), the paper's network
  for s in $(seq 101 118); do fgo-sim --preset deep_urban --duration 600 --rate 1 --seed $s -o du_$s.mcap; done
  fgo-train --model attn_lstm du_1*.mcap -o my_attn_lstm.npz

  # ablation (paper Table VI), separate validation drive, 10 s windows
  fgo-train --model attn_lstm --no-attention du_1*.mcap --val du_150.mcap --steps 10 -o no_att.npz

  # classical models; SVM* trains on equal classes
  fgo-train --model xgboost du_1*.mcap -o xgb.npz
  fgo-train --model svm --balanced du_1*.mcap -o svm_star.npz

  # real drives labelled by fgo-label mixed in, each of their observations weighing twice a simulated one
  fgo-label berlin.mcap -o berlin_labelled.mcap
  fgo-train --model xgboost du_1*.mcap berlin_labelled.mcap --source-weight reference-residual=2 -o xgb_real.npz

  # fine-tune the shipped network on them (its weights and feature scaler as the start)
  fgo-train --model attn_lstm --init attn_lstm du_101.mcap hk_labelled.mcap --epochs 8 --lr 5e-4 -o attn_hk.npz

  # then run it as a gate
  fgo-run --gate attn_lstm --model my_attn_lstm.npz drive.mcap
"""

_EVAL_EXAMPLES = """\
examples:
  # a shipped model on unseen simulated drives
  fgo-eval --model attn_lstm du_201.mcap du_202.mcap --out eval_attn

  # your own model, with feature permutation importance
  fgo-eval --model my_attn_lstm.npz test.mcap --out eval_mine --importance

  # the real smartLoc labels (convert first)
  D=../shared/data/berlin_potsdamer_platz
  fgo-convert smartloc $D/nlos_labels_rxm_rawx_first60s.csv --nav $D/brdc1580.16n --nav $D/brdc1580.16g -o berlin_labels.mcap
  fgo-eval --model xgboost berlin_labels.mcap --out eval_berlin_xgb

  # many logs: quoted glob patterns or a manifest (one path or pattern per line, # comments); the
  # logs' features are extracted in parallel (2 local workers, or a Ray cluster with --ray auto)
  fgo-eval --model attn_lstm 'sims/du_2*.mcap' --out eval_fleet
  fgo-eval --model attn_lstm --manifest test_drives.txt --out eval_fleet --ray auto

With several logs the metrics are those of all their observations together (as one log), and
metrics.md / metrics.json add one row per log ("per_log").
"""


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache-dir", type=Path, metavar="DIR",
                   help="feature cache folder (default $FGO_CACHE_DIR/features or ~/.cache/fgo/features)")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the feature cache")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("--threads", type=int_in(1, 256), default=2, metavar="N", help="CPU threads (default %(default)s)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")


def build_train_parser() -> argparse.ArgumentParser:
    p = FgoArgumentParser(
        prog="fgo-train", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train an NLOS detector on labelled fgo MCAP logs (features: elevation, azimuth, C/N0, "
                    "LS residual and its RSS over a window; see docs/gates.md). Writes one model file and, "
                    "for the networks, the loss curves as PNG next to it.",
        epilog=_TRAIN_EXAMPLES)
    p.add_argument("--model", required=True, choices=_KINDS, help="model kind")
    p.add_argument("train", type=Path, nargs="+", metavar="TRAIN.mcap", help="labelled training log(s)")
    p.add_argument("--val", type=Path, nargs="+", action="extend", default=[], metavar="VAL.mcap",
                   help="validation log(s) (default: time blocks cut from the training logs)")
    p.add_argument("-o", "--out", type=Path, required=True, metavar="MODEL.npz", help="model file to write")
    g = p.add_argument_group("mixing and fine-tuning")
    g.add_argument("--source-weight", action="append", default=[], metavar="SOURCE=W",
                   help="weight of every observation whose log's labels come from SOURCE (simulator-raytrace, "
                        "receiver-tracking, reference-residual; as recorded in /labels/nlos; repeatable; default 1)")
    g.add_argument("--init", metavar="NAME|PATH",
                   help="networks: start from this model's weights (a shipped model's name or a file) and keep its "
                        "feature scaler and architecture")
    g.add_argument("--refit-scaler", action="store_true",
                   help="with --init: normalise the features by the new training data instead of the model's scaler")
    g = p.add_argument_group("features")
    g.add_argument("--steps", type=int_in(1, 600), default=5, metavar="T", help="window length in steps (default %(default)s)")
    g.add_argument("--step-s", type=float_in(0.01, 600.0), default=1.0, metavar="S", help="step spacing, s (default %(default)s)")
    g.add_argument("--elevation-mask", type=float_in(-90.0, 90.0, hi_open=True), default=10.0, metavar="DEG",
                   help="candidate elevation mask, as the smoother's (default %(default)s)")
    g = p.add_argument_group("validation")
    g.add_argument("--val-fraction", type=float_in(0.0, 1.0, hi_open=True), default=0.15, help="share of time blocks (default %(default)s)")
    g.add_argument("--val-block-s", type=positive_float, default=60.0, metavar="S", help="block length (default %(default)s)")
    g.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0, help="seed of the split, initialisation and shuffling")
    g = p.add_argument_group("networks (attn_lstm, lstm)")
    g.add_argument("--epochs", type=int_in(1, 100_000), help="training epochs (default 30)")
    g.add_argument("--batch-size", type=int_in(1, 100_000), help="receiver epochs per step (default 32)")
    g.add_argument("--lr", type=float_in(0.0, 10.0, lo_open=True), help="Adam learning rate (default 2e-3)")
    g.add_argument("--hidden", type=int_in(1, 4096), help="LSTM width (default 32)")
    g.add_argument("--heads", type=int_in(1, 64), help="attention heads (attn_lstm, default 4)")
    g.add_argument("--error-weight", type=float_in(0.0, 1e6), help="weight of the L1 error loss (default 0.2)")
    g.add_argument("--no-attention", action="store_true", help="attn_lstm ablation: no cross-satellite attention")
    g.add_argument("--no-bilstm", action="store_true", help="attn_lstm ablation: unidirectional LSTM header")
    g.add_argument("--no-azimuth-augment", action="store_true",
                   help="do not turn each training epoch's azimuths by a random angle (see docs/gates.md)")
    g = p.add_argument_group("classical (svm, xgboost)")
    g.add_argument("--balanced", action="store_true", help="svm: undersample to equal classes (the paper's SVM*)")
    g.add_argument("--max-train-samples", type=int_in(2, 10_000_000), help="svm: training subsample size (default 20000)")
    _common(p)
    return p


def build_eval_parser() -> argparse.ArgumentParser:
    p = FgoArgumentParser(
        prog="fgo-eval", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Score an NLOS model on labelled fgo MCAP logs: precision, recall and F1 of LOS and NLOS, "
                    "accuracy, balanced accuracy and the error MAE, as JSON and as a table in the paper's format.",
        epilog=_EVAL_EXAMPLES)
    p.add_argument("--model", required=True, metavar="NAME|PATH",
                   help=f"shipped model ({', '.join(_KINDS)}) or a model file")
    p.add_argument("test", nargs="*", metavar="TEST.mcap",
                   help="labelled log(s): paths or quoted glob patterns ('sims/du_2*.mcap')")
    p.add_argument("--manifest", type=Path, action="append", default=[], metavar="FILE",
                   help="text file listing logs, one path or glob pattern per line (# comments; relative to the "
                        "file's folder); repeatable")
    p.add_argument("--jobs", type=int_in(1, 64), default=2, metavar="N",
                   help="worker processes extracting the logs' features (at most 2; 1: in this process; "
                        "default %(default)s)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="extract the features on a Ray cluster instead: auto, HOST:PORT, ray://HOST:PORT or local "
                        "(needs the ray package)")
    p.add_argument("--out", type=Path, metavar="DIR", help="write metrics.json, metrics.md (and importance.png) here")
    p.add_argument("--threshold", type=float_in(0.0, 1.0), default=0.5, help="NLOS when p(NLOS) > this (default %(default)s)")
    p.add_argument("--name", help="model name in the table (default: the --model argument)")
    p.add_argument("--importance", action="store_true", help="feature permutation importance (PNG with --out)")
    p.add_argument("--importance-repeats", type=int_in(1, 1000), default=3, metavar="N", help="shuffles per feature")
    _common(p)
    return p


def _progress_bar(total: int, desc: str, disable: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="epoch", disable=disable or None, file=sys.stderr, leave=False)


def _feature_config(args: argparse.Namespace):
    from gate.features import FeatureConfig

    return FeatureConfig(n_steps=args.steps, step_s=args.step_s, elevation_mask_deg=args.elevation_mask)


def _net_params(args: argparse.Namespace) -> dict:
    params: dict = {"n_threads": args.threads, "azimuth_augment": not args.no_azimuth_augment}
    for opt, key in (("epochs", "epochs"), ("batch_size", "batch_size"), ("lr", "lr"), ("hidden", "hidden_size"),
                     ("error_weight", "error_weight")):
        v = getattr(args, opt)
        if v is not None:
            params[key] = v
    if args.model == "attn_lstm":
        if args.heads is not None:
            params["n_heads"] = args.heads
        params["attention"] = not args.no_attention
        params["bilstm"] = not args.no_bilstm
    return params


def _params(args: argparse.Namespace) -> dict:
    if args.init is not None:
        if args.model not in ("attn_lstm", "lstm"):
            raise InputError(f"--init fine-tunes a network (attn_lstm, lstm); train {args.model} afresh on the "
                             f"mixed logs")
        arch = [o for o, v in (("--hidden", args.hidden), ("--heads", args.heads)) if v is not None]
        arch += [o for o, v in (("--no-attention", args.no_attention), ("--no-bilstm", args.no_bilstm)) if v]
        arch += [o for o, v in (("--steps", args.steps != 5), ("--step-s", args.step_s != 1.0),
                                ("--elevation-mask", args.elevation_mask != 10.0)) if v]
        if arch:
            raise InputError(f"{', '.join(arch)}: the architecture and feature window come from the --init model")
    elif args.refit_scaler:
        raise InputError("--refit-scaler applies with --init only")
    if args.model in ("attn_lstm", "lstm"):
        if args.model == "lstm" and (args.no_attention or args.no_bilstm or args.heads is not None):
            raise InputError("--no-attention, --no-bilstm and --heads apply to attn_lstm only")
        if args.balanced or args.max_train_samples is not None:
            raise InputError("--balanced and --max-train-samples apply to svm only")
        return _net_params(args)
    if args.no_attention or args.no_bilstm or args.no_azimuth_augment or any(getattr(args, k) is not None for k in
                                                  ("epochs", "batch_size", "lr", "hidden", "heads", "error_weight")):
        raise InputError(f"network options (--epochs, --lr, --hidden, ...) do not apply to {args.model}")
    if args.model == "svm":
        params = {"balanced": args.balanced}
        if args.max_train_samples is not None:
            params["max_train_samples"] = args.max_train_samples
        return params
    if args.balanced or args.max_train_samples is not None:
        raise InputError("--balanced and --max-train-samples apply to svm only")
    return {"n_jobs": args.threads}


def _check_inputs(paths: list[Path]) -> None:
    for p in paths:
        if not Path(p).is_file():
            raise InputError(f"{p}: no such log file")


def _train(args: argparse.Namespace) -> None:
    import torch

    from gate.features import load_feature_sets
    from gate.learned import load_model, save_model
    from gate.train import label_source_of, parse_source_weights, plot_loss_curves, row_weights, train_model

    torch.set_num_threads(max(1, args.threads))
    params = _params(args)
    if args.init is not None:
        params = {k: v for k, v in params.items() if k not in ("attention", "bilstm")}  # the model's own
    source_weights = parse_source_weights(args.source_weight)
    init = load_model(args.init) if args.init is not None else None
    cfg = _feature_config(args)
    if init is not None:  # the model's window (and elevation mask unless given)
        cfg = init.features
    _check_inputs(args.train + args.val)
    out = args.out if args.out.suffix == ".npz" else args.out.with_name(args.out.name + ".npz")
    png = out.with_name(out.stem + "_loss.png")
    from plumbing.products import OutputSet

    # Checked now, nothing created; model and loss plot are written as one set at the end.
    outs = OutputSet(force=args.force)
    outs.file(out, what="model", parents=True)
    outs.file(png, what="loss plot", parents=True)
    t0 = time.perf_counter()
    cache = dict(cache_dir=args.cache_dir, use_cache=not args.no_cache, require_labels=True)
    train = load_feature_sets(args.train, cfg, **cache)
    val = load_feature_sets(args.val, cfg, **cache) if args.val else None
    log_sources = [label_source_of(p) for p in args.train]
    weight = row_weights(train, log_sources, source_weights)
    t_feat = time.perf_counter() - t0
    n_ep = int(params.get("epochs", 30)) if args.model in ("attn_lstm", "lstm") else 1
    with _progress_bar(n_ep, f"fgo-train {args.model}", args.no_progress) as bar:
        def progress(done: int, total: int, stats: dict) -> None:
            bar.set_postfix({k: f"{v:.4g}" for k, v in stats.items()})
            bar.update(done - bar.n)
        model, report = train_model(args.model, train, val, params=params, val_fraction=args.val_fraction,
                                    val_block_s=args.val_block_s, seed=args.seed, sample_weight=weight, init=init,
                                    refit_scaler=args.refit_scaler, progress=progress)
    model.meta["training"].update(
        label_sources={Path(p).name: s.value or "unknown" for p, s in zip(args.train, log_sources)},
        source_weights={s.value: w for s, w in source_weights.items()},
        init=None if init is None else {"model": str(args.init), **model.meta["training"].get("init", {})})
    with outs.writing():
        save_model(model, outs.path(out), force=args.force)
        if report.history.get("train_loss"):
            plot_loss_curves(report.history, outs.path(png), title=f"{args.model}: {out.name}")
    vm = report.val_metrics
    val_txt = (f"validation NLOS F1 {vm['nlos_f1']:.3f}, balanced accuracy {vm['balanced_accuracy']:.3f} "
               f"({report.n_val_obs} obs)") if vm else "no validation observations"
    print(f"fgo-train: wrote {out} ({args.model}, {out.stat().st_size / 1024:.0f} kB): {report.n_train_obs} training "
          f"observations ({100 * report.train_nlos_fraction:.1f} % NLOS) from {len(args.train)} log(s); {val_txt}; "
          f"features {t_feat:.1f} s, training {report.seconds:.1f} s")


def _eval(args: argparse.Namespace) -> None:
    import torch

    from gate.evaluate import evaluate_model, metrics_table, permutation_importance, plot_importance
    from gate.features import FeatureSet
    from gate.learned import load_model

    torch.set_num_threads(max(1, args.threads))
    if not 0.0 <= args.threshold <= 1.0:
        raise InputError(f"--threshold must be in [0, 1], got {args.threshold}")
    from plumbing.log_sets import expand_logs, log_names

    if not args.test and not args.manifest:
        raise InputError("no log given (TEST.mcap, a quoted glob pattern, or --manifest FILE)")
    model = load_model(args.model)
    args.test = expand_logs(args.test, args.manifest)
    # importance.png always belongs to the set: a run without --importance removes an older one
    # (with --force) rather than leave it beside metrics it does not describe
    products = ["metrics.json", "metrics.md", "importance.png"]
    from plumbing.products import OutputSet

    outs = OutputSet(force=args.force)  # checked now, nothing created; written as one set at the end
    out_dir = outs.folder(args.out, products) if args.out else None
    per_log_sets = _features_of_logs(args, model.features)
    fs = FeatureSet.concat(per_log_sets)  # as gate.features.load_feature_sets, one log included
    if not np.any(fs.labelled):
        raise InputError(f"{', '.join(map(str, args.test))}: no observation with a 0/1 NLOS label")
    res = evaluate_model(model, fs, threshold=args.threshold)
    name = args.name or str(args.model)
    metrics = {**res.metrics, "model": name, "model_kind": model.kind, "test_logs": [str(p) for p in args.test]}
    per_log = {}
    if len(per_log_sets) > 1:
        for log_name, sub in zip(log_names(args.test), per_log_sets):
            if np.any(sub.labelled):
                per_log[log_name] = evaluate_model(model, sub, threshold=args.threshold).metrics
        metrics["per_log"] = per_log
    if args.importance:
        imp = permutation_importance(model, fs, n_repeats=args.importance_repeats, threshold=args.threshold)
        metrics["permutation_importance"] = imp
    table = metrics_table([(name, res.metrics)])
    if per_log:
        table += "\n" + metrics_table(list(per_log.items()), title=f"{name}, per log")
    print(table, end="")
    if res.metrics["error_mae_m"] is not None:
        print(f"pseudorange error MAE {res.metrics['error_mae_m']:.2f} m")
    if args.importance:
        print("permutation importance (drop of balanced accuracy): " +
              ", ".join(f"{k} {v['mean']:.3f}" for k, v in metrics["permutation_importance"].items()))
    if out_dir is not None:
        with outs.writing():
            if args.importance:
                plot_importance(metrics["permutation_importance"], outs.path(out_dir / "importance.png"),
                                title=f"{name}: feature permutation importance")
            outs.path(out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
            outs.path(out_dir / "metrics.md").write_text(table)
        print(f"fgo-eval: wrote {out_dir / 'metrics.json'}")


def _features_of_logs(args: argparse.Namespace, config) -> list:
    """Every test log's :class:`~gate.features.FeatureSet`, in the order of the logs, extracted
    by the local worker processes (``--jobs``) or a Ray cluster (``--ray``); one log, or
    ``--jobs 1``: in this process. A log that cannot be read is an error of the command (the
    metrics need every log); a job whose worker dies is retried once (:mod:`plumbing.pool`)."""
    from gate.evaluate import log_features_job
    from plumbing.errors import FgoError
    from plumbing.pool import JobFailure, JobProgress, LocalExecutor, n_workers

    paths = list(args.test)
    items = [(p, config, args.cache_dir, not args.no_cache, True) for p in paths]
    if args.ray is not None:
        from plumbing.ray_pool import RayExecutor

        executor = RayExecutor(args.ray)
    else:
        executor = LocalExecutor(1 if len(paths) == 1 else n_workers(args.jobs, len(paths)))
    show = not args.no_progress and len(paths) > 1
    with executor, JobProgress("fgo-eval", len(paths), enabled=show, desc="logs") as bar:
        sets = executor.map(log_features_job, items,
                            on_done=lambda i, r: bar.done(f"{paths[i]}: " + (
                                f"{len(r)} observations" if not isinstance(r, JobFailure) else "failed")))
    for p, r in zip(paths, sets):
        if isinstance(r, JobFailure):
            raise FgoError(f"{p}: features could not be extracted ({r.reason})")
    return sets


def train_main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-train``."""
    return cli_main("fgo-train", build_train_parser, _train, argv)


def eval_main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-eval``."""
    return cli_main("fgo-eval", build_eval_parser, _eval, argv)
