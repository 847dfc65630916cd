"""Learned-gate speed: per-epoch inference of the shipped models, and optionally training time.

Run from the repository root::

    python -m benchmarks.bench_gate                      # inference of the shipped gates, 20 satellites
    python -m benchmarks.bench_gate --train-logs D/deep_urban_s1*.mcap --val-logs D/deep_urban_s15*.mcap

Inference: a simulated 1 Hz ``urban`` drive (seed 7, 200 s) gives the
:class:`~gate.base.GateEpoch` s exactly as the smoother builds them; every epoch with at
least ``--n-sats`` candidates is cut to that many satellites, and each gate's ``decide``
is timed on it with its window of past epochs (``time.perf_counter``, after a warm-up),
split into feature building (:class:`gate.features.EpochFeatureBuilder`) and the model (the
rest). The gates run their per-epoch inference on one thread (their default). The target
of the paper's network is ≤ 1 ms per epoch with 20 satellites on 2 cores.

Training (``--train-logs``): wall time of ``train_model`` for ``attn_lstm`` with the
shipped model's hyper-parameters on the given logs (feature extraction is reported
separately; it is cached after the first run).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from gate.base import PredictedState, make_gate
from epochs.stream import epoch_stream
from gate.features import EpochFeatureBuilder
from gnss_io.sim.scenario import SimConfig, simulate


def _cut(ge, n: int):
    """The first ``n`` candidates of a GateEpoch."""
    from dataclasses import replace

    idx = np.arange(n)
    e = ge.epoch
    sub = type(e)(e.t_gps_s, **{k: getattr(e, k)[idx] for k in (
        "sat_id", "signal", "freq_hz", "pr_m", "cp_cyc", "doppler_hz", "cn0_dbhz", "pr_std_m", "cp_std_cyc",
        "doppler_std_hz", "lock_s", "lli")})
    return replace(ge, epoch=sub, obs_row=ge.obs_row[idx], clock_system=ge.clock_system[idx],
                   sat_p_ecef_m=ge.sat_p_ecef_m[idx], sat_v_ecef_mps=ge.sat_v_ecef_mps[idx],
                   sat_clk_s=ge.sat_clk_s[idx], sat_clk_drift_sps=ge.sat_clk_drift_sps[idx], el_rad=ge.el_rad[idx],
                   az_rad=ge.az_rad[idx], pr_corrected_m=ge.pr_corrected_m[idx], pr_sigma_m=ge.pr_sigma_m[idx],
                   ls_residual_m=ge.ls_residual_m[idx])


def bench_inference(models: list[str], n_sats: int, n_epochs: int, repeat: int,
                    model_dir: Path | None = None, rate_hz: float = 1.0) -> list[dict]:
    log = simulate(SimConfig(preset="urban", duration_s=200.0 if rate_hz <= 1.0 else 40.0, seed=7,
                             rate_hz=rate_hz)).log
    stream = epoch_stream(log)
    epochs = [_cut(g, n_sats) for g in map(stream.gate_epoch, range(stream.n_epochs)) if len(g) >= n_sats]
    if len(epochs) < 10:
        raise SystemExit(f"only {len(epochs)} epochs with >= {n_sats} satellites")
    rows = []
    for name in models:
        gate = make_gate(name, model=str(model_dir / f"{name}.npz") if model_dir else name)
        cfg = gate.model_.features
        seq = []
        for i, ge in enumerate(epochs):
            past = epochs[max(0, i - int(10 * rate_hz)):i]
            seq.append((ge, tuple(w for w in past if w.t_gps_s >= ge.t_gps_s - gate.window_s)))
        pred = PredictedState.unknown(epochs[0].t_gps_s)
        for ge, win in seq[:20]:  # warm-up (allocations, lazy init)
            gate.decide(ge, win, pred)
        best_total = best_feat = np.inf
        per_call = None
        for _ in range(repeat):
            calls = [seq[k % len(seq)] for k in range(n_epochs)]
            t0 = time.perf_counter()
            times = np.empty(len(calls))
            for k, (ge, win) in enumerate(calls):
                t1 = time.perf_counter()
                gate.decide(ge, win, pred)
                times[k] = time.perf_counter() - t1
            total = (time.perf_counter() - t0) / len(calls)
            t0 = time.perf_counter()
            builder = EpochFeatureBuilder(cfg)
            for ge, win in calls:
                builder(ge, win)
            feat = (time.perf_counter() - t0) / len(calls)
            if total < best_total:
                best_total, per_call = total, times
            best_feat = min(best_feat, feat)
        rows.append({"model": name, "n_sats": n_sats, "rate_hz": rate_hz, "ms_per_epoch_mean": 1e3 * best_total,
                     "ms_per_epoch_median": 1e3 * float(np.median(per_call)),
                     "ms_per_epoch_p95": 1e3 * float(np.percentile(per_call, 95)),
                     "ms_features": 1e3 * best_feat, "ms_model": 1e3 * (best_total - best_feat),
                     "window_steps": cfg.n_steps})
    return rows


def bench_training(train_logs: list[Path], val_logs: list[Path]) -> dict:
    from gate.features import load_feature_sets
    from gate.learned import load_model
    from gate.train import train_model

    shipped = load_model("attn_lstm")
    params = dict(shipped.estimator.get_params())
    t0 = time.perf_counter()
    train = load_feature_sets(train_logs, shipped.features)
    val = load_feature_sets(val_logs, shipped.features) if val_logs else None
    t_feat = time.perf_counter() - t0
    hours = sum(float(np.ptp(train.t_gps_s[train.source == s])) for s in np.unique(train.source)) / 3600.0
    _, report = train_model("attn_lstm", train, val, params=params)
    return {"train_hours": hours, "n_train_obs": report.n_train_obs, "feature_s": t_feat,
            "train_s": report.seconds, "train_min": report.seconds / 60.0, "epochs": params.get("epochs")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=["attn_lstm", "lstm", "svm", "xgboost"])
    ap.add_argument("--model-dir", type=Path, help="read MODEL.npz from here instead of the shipped models")
    ap.add_argument("--n-sats", type=int, default=20)
    ap.add_argument("--rate", type=float, default=1.0, metavar="HZ",
                    help="log rate: the window holds 4.5 s of epochs (5 at 1 Hz, 45 at 10 Hz)")
    ap.add_argument("--epochs", type=int, default=400, help="decide() calls per repeat")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2, help="torch threads for training")
    ap.add_argument("--train-logs", type=Path, nargs="*", default=[])
    ap.add_argument("--val-logs", type=Path, nargs="*", default=[])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    out: dict = {"machine": {"python": platform.python_version(), "torch": torch.__version__,
                             "threads": args.threads, "processor": platform.processor() or platform.machine()}}
    out["inference"] = bench_inference(args.models, args.n_sats, args.epochs, args.repeat, args.model_dir,
                                       args.rate)
    print(f"gate inference, {args.n_sats} satellites per epoch, {args.rate:g} Hz log, gates' default of 1 thread "
          f"(best of {args.repeat}; ms per decide() call):")
    print(f"{'model':<10} {'mean ms':>8} {'median':>8} {'p95':>8} {'features':>9} {'model':>8}")
    for r in out["inference"]:
        print(f"{r['model']:<10} {r['ms_per_epoch_mean']:8.3f} {r['ms_per_epoch_median']:8.3f} "
              f"{r['ms_per_epoch_p95']:8.3f} {r['ms_features']:9.3f} {r['ms_model']:8.3f}")
    if args.train_logs:
        torch.set_num_threads(args.threads)
        tr = bench_training(args.train_logs, args.val_logs)
        out["training"] = tr
        print(f"attn_lstm training: {tr['train_hours']:.2f} h of logs, {tr['n_train_obs']} observations, "
              f"{tr['epochs']} epochs: {tr['train_min']:.1f} min (features {tr['feature_s']:.1f} s)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
