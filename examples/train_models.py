"""Reproduce the shipped NLOS models (gate/models/*.npz) and every table of docs/gates.md.

Run from the repository root (about 20 min on 2 cores, most of it training
the networks)::

    python examples/train_models.py --data ../gate_data              # simulate, train, evaluate
    python examples/train_models.py --data ../gate_data --eval-only  # tables from the shipped models
    python examples/train_models.py --data ../gate_data --ray auto   # the 30 simulations on a Ray cluster

The simulated drives are independent jobs: they run on 2 local worker processes (``--jobs``)
or on a Ray cluster (``--ray ADDRESS``), each drive exactly the ``fgo-sim`` command printed
(seeded: the same file whichever worker made it); a simulation that fails is reported and run
once more, and one that fails twice stops the script before training.

Every step is one of the toolkit's commands (``fgo-sim``, ``fgo-convert``, ``fgo-train``,
``fgo-eval``), called through its entry function and printed as the shell line it equals,
so the commands below are the exact recipe:

* data (all simulated at 1 Hz, 600 s per drive, seeds never reused across roles):
  training ``deep_urban`` seeds 101–118 (3 h), validation ``deep_urban`` 151–152 (other
  cities: the networks keep the epoch with the lowest validation loss; the classical models
  only report validation metrics), in-distribution
  test ``deep_urban`` 201–205, cross-dataset test ``urban`` 301–305; the real smartLoc Berlin
  labels (first 60 s of the drive) converted from ``$FGO_SHARED_DATA``;
* shipped models: ``attn_lstm``, ``lstm``, ``svm``, ``xgboost`` (train on the training drives);
* for the tables only (``DATA/extra_models``): SVM* (``--balanced``) and the two ablations;
* evaluation of every model on every test set: ``DATA/eval/<test>/<model>/metrics.json``,
  combined into ``DATA/eval/results.md`` and ``results.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gate.cli import eval_main, train_main  # noqa: E402
import numpy as np  # noqa: E402

from gate.evaluate import metrics_table  # noqa: E402
from gnss_io.metrics import classification_metrics  # noqa: E402
from gnss_io.cli import convert_main  # noqa: E402
from gnss_io.sim.cli import main as sim_main  # noqa: E402

TRAIN_SEEDS = list(range(101, 119))
VAL_SEEDS = [151, 152]
TEST_SEEDS = list(range(201, 206))
URBAN_SEEDS = list(range(301, 306))
DURATION_S = 600
RATE_HZ = 1

#: the shipped models: name -> fgo-train options (besides logs and output)
SHIPPED = {
    "attn_lstm": ["--model", "attn_lstm", "--epochs", "30"],
    "lstm": ["--model", "lstm", "--epochs", "30"],
    "svm": ["--model", "svm"],
    "xgboost": ["--model", "xgboost"],
}
#: models for the tables only
EXTRA = {
    "svm_balanced": ["--model", "svm", "--balanced"],
    "attn_lstm_no_attention": ["--model", "attn_lstm", "--epochs", "30", "--no-attention"],
    "attn_lstm_no_bilstm": ["--model", "attn_lstm", "--epochs", "30", "--no-bilstm"],
}
LABEL = {"attn_lstm": "DL (ours): attn_lstm", "lstm": "DL [Zhang 2021]: lstm", "svm": "SVM", "svm_balanced": "SVM*",
         "xgboost": "XGBoost", "attn_lstm_no_attention": "w/o Att. Mecha.", "attn_lstm_no_bilstm": "w/o BiLSTM"}


def run(prog: str, fn, argv: list[str]) -> None:
    # each entry point configures logging with its own name; in one process only the first
    # basicConfig would apply
    logging.root.handlers.clear()
    print(f"$ {prog} {' '.join(shlex.quote(a) for a in argv)}", flush=True)
    t0 = time.perf_counter()
    rc = fn(argv)
    if rc != 0:
        raise SystemExit(f"{prog} failed with exit code {rc}")
    print(f"  ({time.perf_counter() - t0:.1f} s)", flush=True)


def drive(data: Path, preset: str, seed: int) -> Path:
    return data / f"{preset}_s{seed}.mcap"


def simulate_one(argv: list[str]) -> float:
    """One ``fgo-sim`` (a pool job: module level); returns its wall time, s."""
    logging.root.handlers.clear()
    t0 = time.perf_counter()
    rc = sim_main(argv)
    if rc != 0:
        raise RuntimeError(f"fgo-sim {' '.join(argv)} failed with exit code {rc}")
    return time.perf_counter() - t0


def simulate_all(data: Path, *, jobs: int = 2, ray: str | None = None) -> None:
    from plumbing.pool import JobFailure, JobProgress, LocalExecutor, n_workers

    data.mkdir(parents=True, exist_ok=True)
    todo = []
    for preset, seeds in (("deep_urban", TRAIN_SEEDS + VAL_SEEDS + TEST_SEEDS), ("urban", URBAN_SEEDS)):
        for s in seeds:
            out = drive(data, preset, s)
            if not out.exists():
                todo.append(["--preset", preset, "--duration", str(DURATION_S), "--rate", str(RATE_HZ),
                             "--seed", str(s), "--no-progress", "-o", str(out)])
    if todo:
        for argv in todo:
            print(f"$ fgo-sim {' '.join(shlex.quote(a) for a in argv)}", flush=True)
        if ray is not None:
            from plumbing.ray_pool import RayExecutor

            executor = RayExecutor(ray)
        else:
            executor = LocalExecutor(n_workers(jobs, len(todo)))
        t0 = time.perf_counter()
        with executor, JobProgress("train_models", len(todo), desc="simulations") as bar:
            res = executor.map(simulate_one, [(a,) for a in todo], retry_errors=True,
                               labels=[f"fgo-sim {Path(a[-1]).name}" for a in todo],
                               on_done=lambda i, r: bar.done(f"{Path(todo[i][-1]).name}: " + (
                                   f"failed twice ({r.reason})" if isinstance(r, JobFailure) else f"{r:.1f} s")))
        failed = [Path(a[-1]).name for a, r in zip(todo, res) if isinstance(r, JobFailure)]
        if failed:
            raise SystemExit(f"{len(failed)} simulation(s) failed twice: {', '.join(failed)}")
        print(f"  ({len(todo)} simulations in {time.perf_counter() - t0:.1f} s on {executor.workers} workers)",
              flush=True)
    berlin = data / "berlin_smartloc_labels.mcap"
    shared = Path(os.environ.get("FGO_SHARED_DATA", REPO.parent / "shared" / "data")) / "berlin_potsdamer_platz"
    if not berlin.exists() and shared.is_dir():
        run("fgo-convert", convert_main, ["smartloc", str(shared / "nlos_labels_rxm_rawx_first60s.csv"),
                                          "--nav", str(shared / "brdc1580.16n"), "--nav", str(shared / "brdc1580.16g"),
                                          "-o", str(berlin)])


def train_all(data: Path, models_out: Path, extra_out: Path, which: list[str]) -> None:
    train = [str(drive(data, "deep_urban", s)) for s in TRAIN_SEEDS]
    val = [str(drive(data, "deep_urban", s)) for s in VAL_SEEDS]
    for name, opts in {**SHIPPED, **EXTRA}.items():
        if which and name not in which:
            continue
        out = (models_out if name in SHIPPED else extra_out) / f"{name}.npz"
        out.parent.mkdir(parents=True, exist_ok=True)
        # every model trains on all training drives; the networks keep their best epoch on the
        # validation drives, the classical models only report their validation metrics
        run("fgo-train", train_main, [*opts, *train, "--val", *val, "-o", str(out), "--force", "--no-progress"])


def evaluate_all(data: Path, models_out: Path, extra_out: Path) -> dict:
    tests = {
        "deep_urban": [str(drive(data, "deep_urban", s)) for s in TEST_SEEDS],
        "urban": [str(drive(data, "urban", s)) for s in URBAN_SEEDS],
        "berlin": [str(data / "berlin_smartloc_labels.mcap")],
    }
    results: dict = {}
    for test, logs in tests.items():
        if not all(Path(p).exists() for p in logs):
            print(f"skipping {test}: logs missing")
            continue
        for name in [*SHIPPED, *EXTRA]:
            path = (models_out / f"{name}.npz") if name in SHIPPED else (extra_out / f"{name}.npz")
            if not path.exists():
                continue
            out = data / "eval" / test / name
            imp = ["--importance"] if name in SHIPPED else []
            run("fgo-eval", eval_main, ["--model", str(path), *logs, "--out", str(out), "--name", LABEL[name],
                                        "--force", *imp])
            results.setdefault(test, {})[name] = json.loads((out / "metrics.json").read_text())
    return results


def write_tables(data: Path, results: dict) -> None:
    titles = {"deep_urban": "Train deep_urban (seeds 101-118), test deep_urban (seeds 201-205)",
              "urban": "Cross-dataset: train deep_urban, test urban (seeds 301-305)",
              "berlin": "Real data: shipped sim-trained models on the smartLoc Berlin labels (first 60 s)"}
    parts = []
    for test, by_model in results.items():
        main_rows = [(LABEL[n], m) for n, m in by_model.items() if not n.startswith("attn_lstm_no")]
        # the reference every detector must beat: answer NLOS always (balanced accuracy 0.5)
        frac = next(iter(by_model.values()))["nlos_fraction"]
        n = next(iter(by_model.values()))["n_obs"]
        y = np.r_[np.ones(int(round(frac * n))), np.zeros(n - int(round(frac * n)))]
        main_rows.append(("constant NLOS", classification_metrics(y, np.ones(n))))
        parts.append(metrics_table(main_rows, title=titles[test]))
        abl = [(LABEL[n], m) for n, m in by_model.items() if n.startswith("attn_lstm_no")]
        if abl:
            parts.append(metrics_table(abl, title=f"Ablations ({test})"))
        mae = {LABEL[n]: m["error_mae_m"] for n, m in by_model.items() if m.get("error_mae_m") is not None}
        if mae:
            parts.append("Pseudorange error MAE (m): " + ", ".join(f"{k} {v:.2f}" for k, v in mae.items()) + "\n")
        imp = {LABEL[n]: m["permutation_importance"] for n, m in by_model.items() if "permutation_importance" in m}
        if imp:
            feats = list(next(iter(imp.values())))
            lines = ["| Model | " + " | ".join(feats) + " |", "|---|" + "---:|" * len(feats)]
            lines += [f"| {k} | " + " | ".join(f"{v[f]['mean']:.3f}" for f in feats) + " |" for k, v in imp.items()]
            parts.append(f"**Permutation importance ({test}; drop of balanced accuracy)**\n\n" + "\n".join(lines) + "\n")
    (data / "eval").mkdir(parents=True, exist_ok=True)
    (data / "eval" / "results.md").write_text("\n".join(parts))
    (data / "eval" / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    print("\n".join(parts))
    print(f"wrote {data / 'eval' / 'results.md'}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="folder for the simulated logs and results")
    ap.add_argument("--models-out", type=Path, default=REPO / "gate" / "models", help="where the shipped models go")
    ap.add_argument("--eval-only", action="store_true", help="evaluate existing models only")
    ap.add_argument("--only", nargs="*", default=[], help="train only these model names")
    ap.add_argument("--jobs", type=int, default=2, help="local worker processes for the simulations (default 2)")
    ap.add_argument("--ray", metavar="ADDRESS", help="simulate on a Ray cluster (auto, HOST:PORT, local) instead")
    args = ap.parse_args(argv)
    extra = args.data / "extra_models"
    simulate_all(args.data, jobs=args.jobs, ray=args.ray)
    if not args.eval_only:
        train_all(args.data, args.models_out, extra, args.only)
    write_tables(args.data, evaluate_all(args.data, args.models_out, extra))
    return 0


if __name__ == "__main__":
    sys.exit(main())
