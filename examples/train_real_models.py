"""Rebuild the shipped real-trained NLOS models (gate/models/*_sim_hk*.npz) and the recipe the
leave-one-drive-out benchmark (benchmarks/bench_real_training.py) trains every fold with.

Run from the repository root (measured 2026-12-22 on 2 cores shared with other jobs: 18 min for
one network fine-tune, 5 min for the SVM; idle machine: a fraction of that)::

    FGO_SHARED_DATA=../shared/data nice -n 5 python examples/train_real_models.py --data /tmp/gate_data

Every step is one of the toolkit's commands, called through its entry function and printed as
the shell line it equals:

* the real drives: ``fgo-convert`` (exactly as ``benchmarks/bench_real.py``) and ``fgo-label``
  (labels from the reference trajectory, source ``reference-residual``): ``berlin`` (smartLoc
  Potsdamer Platz, the whole drive, libRSF's reference; satellites for the labels from the
  day's precise orbits and clocks, ``--sp3 gbm19001.sp3``) and ``hk_tst_static`` (static
  receiver at a surveyed point, ``--truth-static``). The walk is left out: its RTK reference is ~12 m
  off (an imprecise base), and a constant offset removed by fitting it to the drive's own
  pseudoranges would be a label made from the data it labels;
* the simulated drives of the shipped recipe (``examples/train_models.py``: ``deep_urban``
  seeds 101-118, 600 s at 1 Hz; the same files when ``--data`` is shared);
* the recipe, fixed before any real drive was evaluated:

  - the networks (``attn_lstm``, ``lstm``) fine-tune the shipped sim-trained model
    (``--init``: its weights and feature scaler) for 6 passes at a learning rate of 5e-4 on
    the real drive(s) plus two simulated drives (101, 102: the simulator's ray-traced
    labels keep the model from forgetting them), validation time blocks of the same logs;
  - the classical models (``svm``, ``xgboost``) train afresh on all 18 simulated drives plus
    the real drive(s);
  - every real observation weighs ``REAL_WEIGHT`` (2) simulated ones (``--source-weight
    reference-residual=2``), seed 0.

Shipped (``--gate <kind> --gate-arg model=<name>``; the default ``attn_lstm`` etc. stay
sim-only and never see Berlin):

* ``<kind>_sim_hk``: sim + Hong Kong; never saw any Berlin data (Berlin stays a real test);
* ``<kind>_sim_hk_berlin``: sim + Hong Kong + the whole Berlin drive.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from epochs.cli import main as label_main  # noqa: E402
from examples.train_models import TRAIN_SEEDS, DURATION_S, RATE_HZ, drive, run  # noqa: E402
from gate.cli import train_main  # noqa: E402
from gnss_io.cli import convert_main  # noqa: E402
from gnss_io.sim.cli import main as sim_main  # noqa: E402

KINDS = ("attn_lstm", "lstm", "svm", "xgboost")
#: the real drives: name -> fgo-label options (from the shared data folder); bench_real converts them
HK_POINT = "22.299915404,114.177707462,4.89"  # surveyed antenna (hk_tst_static_2020/README.md)
REAL_DRIVES = {
    # the precise orbits and clocks of the day for the labels (GLONASS broadcast clocks are off by metres;
    # docs/gates.md, "Labels from a reference trajectory"); the log itself keeps the broadcast records
    "berlin": lambda data: ["--sp3", str(data / "berlin_potsdamer_platz" / "gbm19001.sp3")],
    "hk_tst_static": lambda data: ["--truth-static", HK_POINT],
}
#: weight of an observation labelled from a reference trajectory against a simulated one
REAL_WEIGHT = 2.0
#: simulated drives the fine-tuned networks keep seeing (replay of the simulator's labels)
REPLAY_SEEDS = (101, 102)
#: fgo-train options of the two regimes' sim+real training
NET_OPTIONS = ["--epochs", "6", "--lr", "5e-4"]


def shared_data_dir() -> Path:
    return Path(os.environ.get("FGO_SHARED_DATA", REPO.parent / "shared" / "data"))


def labelled_drive(data: Path, name: str) -> Path:
    """``fgo-convert`` + ``fgo-label`` of a real drive (once); the labelled log's path."""
    from benchmarks.bench_real import RECORDINGS

    rec = next(r for r in RECORDINGS if r.name == name)
    raw, out = data / f"{name}.mcap", data / f"{name}_labelled.mcap"
    if not raw.exists():
        run("fgo-convert", convert_main, rec.convert_args(shared_data_dir(), raw))
    if not out.exists():
        run("fgo-label", label_main, [str(raw), "-o", str(out), *REAL_DRIVES[name](shared_data_dir())])
    return out


def sim_drives(data: Path, seeds) -> list[Path]:
    """The shipped recipe's simulated training drives (simulated once)."""
    paths = []
    for s in seeds:
        out = drive(data, "deep_urban", s)
        if not out.exists():
            run("fgo-sim", sim_main, ["--preset", "deep_urban", "--duration", str(DURATION_S), "--rate", str(RATE_HZ),
                                      "--seed", str(s), "--no-progress", "-o", str(out)])
        paths.append(out)
    return paths


def train_mixed(kind: str, data: Path, real: list[Path], out: Path, *, seed: int = 0) -> Path:
    """Train ``kind`` on simulated drives plus the labelled real logs ``real`` (the recipe above)."""
    if out.exists():
        return out
    weight = ["--source-weight", f"reference-residual={REAL_WEIGHT:g}"]
    if kind in ("attn_lstm", "lstm"):
        logs = [*sim_drives(data, REPLAY_SEEDS), *real]
        argv = ["--model", kind, "--init", kind, *NET_OPTIONS]
    else:
        logs = [*sim_drives(data, TRAIN_SEEDS), *real]
        argv = ["--model", kind]
    run("fgo-train", train_main, [*argv, *map(str, logs), *weight, "--seed", str(seed), "--no-progress",
                                  "-o", str(out)])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="folder for the converted, labelled and simulated logs")
    ap.add_argument("--models-out", type=Path, default=REPO / "gate" / "models", help="where the models go")
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma-separated model kinds (default: all four)")
    args = ap.parse_args(argv)
    args.data.mkdir(parents=True, exist_ok=True)
    hk, berlin = labelled_drive(args.data, "hk_tst_static"), labelled_drive(args.data, "berlin")
    for kind in args.kinds.split(","):
        train_mixed(kind, args.data, [hk], args.models_out / f"{kind}_sim_hk.npz")
        train_mixed(kind, args.data, [hk, berlin], args.models_out / f"{kind}_sim_hk_berlin.npz")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
