"""Where the shipped networks go wrong on the in-distribution test drives, and why.

    python benchmarks/gate_errors.py                 # deep_urban seeds 201-205, 600 s at 1 Hz
    python benchmarks/gate_errors.py --seeds 201 202 --models attn_lstm

Re-simulates the test drives of ``examples/train_models.py`` (same preset, seeds, duration and
rate, so the same logs), predicts every labelled gate candidate with each shipped model and
joins the false alarms (LOS called NLOS) and misses (NLOS called LOS) with the simulator's
own truth (``SimDetails``): how many false alarms are line-of-sight signals shadowed near the
receiver, and what C/N0, elevation, LS residual and true error the mistakes have.
docs/gates.md ("What the numbers mean") quotes this.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gate.features import FeatureConfig, features_from_log  # noqa: E402
from gate.learned import load_model  # noqa: E402
from gnss_io.sim.scenario import SimConfig, simulate  # noqa: E402


def joined_rows(seeds: list[int], duration_s: float, models: dict) -> dict[str, np.ndarray]:
    """Per labelled candidate: label, shadowing loss, C/N0, elevation, |residual|, |error|, predictions.

    The feature set carries labels and errors already; only the shadowing loss comes from the
    simulator's per-observation details, joined by (time, satellite)."""
    parts: list[dict] = []
    for seed in seeds:
        res = simulate(SimConfig(preset="deep_urban", duration_s=duration_s, seed=seed, rate_hz=1.0))
        log, det = res.log, res.details
        fs = features_from_log(log, FeatureConfig())
        row = {(round(t, 3), s): i for i, (t, s) in enumerate(zip(log.obs.t_gps_s.tolist(), log.obs.sat_id.tolist()))}
        idx = np.array([row[(round(t, 3), s)] for t, s in zip(fs.t_gps_s.tolist(), fs.sat_id.tolist())])
        part = {"nlos": fs.nlos, "shadow_db": det.shadow_loss_db[idx], "cn0_dbhz": fs.X[:, -1, 2],
                "el_deg": np.degrees(fs.X[:, -1, 0]), "abs_res_m": np.abs(fs.X[:, -1, 3]),
                "abs_err_m": np.abs(fs.pr_error_m)}
        for name, model in models.items():
            part[name] = model.estimator.predict_proba(fs.X, groups=fs.group)[:, 1] > 0.5
        parts.append(part)
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    keep = d["nlos"] >= 0
    return {k: v[keep] for k, v in d.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", nargs="+", type=int, default=[201, 202, 203, 204, 205])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--models", nargs="+", default=["attn_lstm", "lstm"])
    args = ap.parse_args(argv)
    models = {m: load_model(m) for m in args.models}
    d = joined_rows(args.seeds, args.duration, models)
    los, nlos = d["nlos"] == 0, d["nlos"] == 1
    print(f"deep_urban seeds {', '.join(map(str, args.seeds))}: {los.sum()} LOS, {nlos.sum()} NLOS labelled candidates; "
          f"{100 * np.mean(d['shadow_db'][los] > 0):.0f} % of the LOS ones shadowed near the receiver\n")
    print("| model | false alarms | of them shadowed | median C/N0 | median el | misses | median C/N0 | "
          "median abs LS residual | median abs true error |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name in models:
        fa, miss = los & d[name], nlos & ~d[name]
        print(f"| {name} | {fa.sum()} | {100 * np.mean(d['shadow_db'][fa] > 0):.0f} % | "
              f"{np.median(d['cn0_dbhz'][fa]):.1f} dB-Hz | {np.median(d['el_deg'][fa]):.0f}° | {miss.sum()} | "
              f"{np.median(d['cn0_dbhz'][miss]):.1f} dB-Hz | {np.median(d['abs_res_m'][miss]):.1f} m | "
              f"{np.median(d['abs_err_m'][miss]):.1f} m |")
    print(f"\nall NLOS: median C/N0 {np.median(d['cn0_dbhz'][nlos]):.1f} dB-Hz, median abs true error "
          f"{np.median(d['abs_err_m'][nlos]):.1f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
