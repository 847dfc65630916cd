"""Leave-one-drive-out over the real drives (issue 12): do real labels help the NLOS gates?

For every real drive with labels from ``fgo-label`` (``berlin``: the whole smartLoc drive;
``hk_tst_static``: a static receiver in a Hong Kong street canyon; the walk is left out, see
``examples/train_real_models.py``), held out in turn:

* regime ``sim``: the shipped models (``gate/models/<kind>.npz``, simulated drives only);
* regime ``sim+real``: the recipe of ``examples/train_real_models.py`` with the *other* real
  drive(s) only: no part of the held-out drive is ever trained or validated on;
* detection: ``fgo-eval`` on the held-out drive's labels (balanced accuracy, NLOS F1, the
  NLOS base rate of its labelled observations, error MAE for the networks);
* positioning: ``fgo-run`` on the held-out drive for every model and regime, excluding at
  p(NLOS) > 0.5, without and with a Cauchy kernel; for the networks also the predicted error
  put to work instead of exclusion (``threshold=1``): de-weighting (``deweight=1``) and bias
  correction (``correct_bias=true``), with Cauchy; the passthrough gate as reference.

The settings (weights, epochs, learning rate, the gate options above) were fixed before any
held-out drive was evaluated. The configuration reported for Berlin as "chosen" is the one
with the lowest h_rmse on Hong Kong (``--choose-on``), never chosen on Berlin.

    FGO_SHARED_DATA=../shared/data nice -n 5 python benchmarks/bench_real_training.py --data /tmp/gate_data \\
        --work /tmp/gate_data/bench_real_training

Models, metrics and runs already in ``--work`` are reused; ``--collect`` only reports them,
``--modes`` restricts the positioning modes. Measured 2026-12-22 (all cells, docs/gates.md,
"Training on real drives"): chosen on Hong Kong lstm|bias+cauchy|sim, 6.84 m on Berlin.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.bench_real import _bin, _run_full  # noqa: E402
from examples.train_models import run  # noqa: E402
from examples.train_real_models import KINDS, REAL_DRIVES, labelled_drive, train_mixed  # noqa: E402
from gate.cli import eval_main  # noqa: E402

NETS = ("attn_lstm", "lstm")
#: (label, fgo-run options) of the positioning runs of a learned gate
MODES = (("exclude", []), ("exclude+cauchy", ["--robust", "cauchy"]))
NET_MODES = (("deweight+cauchy", ["--gate-arg", "threshold=1", "--gate-arg", "deweight=1", "--robust", "cauchy"]),
             ("bias+cauchy", ["--gate-arg", "threshold=1", "--gate-arg", "correct_bias=true", "--robust", "cauchy"]))


#: --collect: report what --work holds, train and run nothing (cells not there: "not run")
COLLECT = False


def fold_models(data: Path, work: Path, held_out: str) -> dict[str, dict[str, str]]:
    """regime -> kind -> model (shipped name or trained file) for the fold that holds ``held_out`` out."""
    real = [labelled_drive(data, d) for d in REAL_DRIVES if d != held_out]
    path = {k: work / "models" / f"without_{held_out}" / f"{k}.npz" for k in KINDS}
    trained = {k: str(p if COLLECT else train_mixed(k, data, real, p)) for k, p in path.items()}
    return {"sim": {k: k for k in KINDS}, "sim+real": trained}


def detection(model: str, log: Path, out: Path) -> dict | None:
    if not (out / "metrics.json").exists():
        if COLLECT:
            return None
        run("fgo-eval", eval_main, ["--model", model, str(log), "--out", str(out), "--force", "--no-progress"])
    return json.loads((out / "metrics.json").read_text())


def positioning(gate: str, model: str | None, options: list[str], log: Path, out: Path, timeout_s: float) -> dict:
    if not (out / "summary.json").exists():
        if COLLECT:
            return {"status": "not run"}
        cmd = [_bin("fgo-run"), "--gate", gate, *(["--gate-arg", f"model={model}"] if model else []), *options,
               str(log), "--out", str(out), "--no-viewer", "--no-progress", "--force"]
        print("$ " + " ".join(cmd), flush=True)
        code, msg, wall, _ = _run_full(cmd, timeout_s)
        if code != 0:
            return {"status": f"FAILED ({code}): {msg[:160]}"}
    s = json.loads((out / "summary.json").read_text())
    return {"h_rmse_m": s.get("h_rmse_m"), "h_p95_m": s.get("h_p95_m"), "n_excluded": s.get("n_excluded"),
            "n_obs": s.get("n_obs"), "status": "ok"}


def table(results: dict) -> str:
    lines = ["| held-out drive | NLOS base rate (labelled obs) | model | regime | balanced acc. | NLOS F1 | "
             "error MAE, m |", "|---|---:|---|---|---:|---:|---:|"]
    for drive, r in results.items():
        for kind in KINDS:
            for regime in ("sim", "sim+real"):
                m = r["detection"][regime][kind]
                if m is None:
                    lines.append(f"| {drive} | | {kind} | {regime} | not run | | |")
                    continue
                mae = f"{m['error_mae_m']:.2f}" if m.get("error_mae_m") is not None else "–"
                lines.append(f"| {drive} | {m['nlos_fraction']:.3f} ({m['n_obs']}) | {kind} | {regime} | "
                             f"{m['balanced_accuracy']:.3f} | {m['nlos_f1']:.3f} | {mae} |")
    lines += ["", "| held-out drive | gate | mode | regime | h_rmse, m | h_p95, m | excluded |",
              "|---|---|---|---|---:|---:|---:|"]
    for drive, r in results.items():
        for key, p in r["positioning"].items():
            gate, mode, regime = key.split("|")
            if p.get("status") != "ok":
                lines.append(f"| {drive} | {gate} | {mode} | {regime} | {p['status']} | | |")
                continue
            exc = f"{p['n_excluded'] / p['n_obs']:.1%}" if p.get("n_obs") else "–"
            lines.append(f"| {drive} | {gate} | {mode} | {regime} | {p['h_rmse_m']:.2f} | {p['h_p95_m']:.2f} | {exc} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="folder of the real and simulated logs (as "
                                                               "examples/train_real_models.py)")
    ap.add_argument("--work", type=Path, required=True, help="folder for the fold models, metrics and runs")
    ap.add_argument("--drives", default=",".join(REAL_DRIVES), help="held-out drives (default: all)")
    ap.add_argument("--no-positioning", action="store_true", help="detection only")
    ap.add_argument("--choose-on", default="hk_tst_static", help="drive whose h_rmse picks the configuration "
                                                                 "reported for the others")
    ap.add_argument("--timeout", type=float, default=900.0, help="per fgo-run, s")
    ap.add_argument("--collect", action="store_true",
                    help="only report the models, metrics and runs --work holds (train and run nothing)")
    ap.add_argument("--modes", default=",".join(m for m, _ in MODES + NET_MODES),
                    help="comma-separated positioning modes to run (default: all)")
    args = ap.parse_args(argv)
    global COLLECT
    COLLECT = args.collect
    args.data.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: dict = {}
    for drive in args.drives.split(","):
        log = labelled_drive(args.data, drive)
        models = fold_models(args.data, args.work, drive)
        r = results.setdefault(drive, {"models": models, "detection": {}, "positioning": {}})
        for regime, by_kind in models.items():
            for kind, model in by_kind.items():
                out = args.work / "eval" / drive / regime.replace("+", "_") / kind
                r["detection"].setdefault(regime, {})[kind] = detection(model, log, out)
        if args.no_positioning:
            continue
        runs = args.work / "runs" / drive
        wanted = set(args.modes.split(","))
        modes = tuple(m for m in MODES if m[0] in wanted)
        net_modes = tuple(m for m in NET_MODES if m[0] in wanted)
        for mode, opts in modes:
            r["positioning"][f"passthrough|{mode}|–"] = positioning("passthrough", None, opts, log,
                                                                    runs / f"passthrough_{mode}", args.timeout)
        for regime, by_kind in models.items():
            for kind, model in by_kind.items():
                for mode, opts in modes + (net_modes if kind in NETS else ()):
                    r["positioning"][f"{kind}|{mode}|{regime}"] = positioning(
                        kind, model, opts, log, runs / f"{kind}_{mode}_{regime.replace('+', '_')}", args.timeout)
    text = table(results)
    if args.choose_on in results and results[args.choose_on]["positioning"]:
        # only configurations run on every held-out drive compete
        ok = {k: v for k, v in results[args.choose_on]["positioning"].items()
              if v.get("status") == "ok" and not k.startswith("passthrough")
              and all(r["positioning"].get(k, {}).get("status") == "ok" for r in results.values())}
        best = min(ok, key=lambda k: ok[k]["h_rmse_m"])
        text += f"\nchosen on {args.choose_on} (lowest h_rmse among the learned gates): {best}\n"
        for drive, r in results.items():
            if drive != args.choose_on and best in r["positioning"]:
                text += f"  on {drive}: h_rmse {r['positioning'][best]['h_rmse_m']:.2f} m\n"
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (args.work / "results.md").write_text(text)
    print(text)
    print(f"wrote {args.work / 'results.md'} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
