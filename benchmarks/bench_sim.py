"""Benchmark of ``fgo-sim`` and the NLOS-fraction table of docs/simulator.md.

    python benchmarks/bench_sim.py                       # 600 s urban at 10 Hz + 100 Hz IMU
    python benchmarks/bench_sim.py --preset deep_urban --duration 300
    python benchmarks/bench_sim.py --nlos-table --seeds 5 --duration 600   # per preset × seed

The benchmark times the simulation and the writing of the MCAP log separately and prints
the seconds and the real-time factor (simulated seconds per wall-clock second). Requirement
(issue 3): 600 s at 10 Hz with ~30 satellites and a 100 Hz IMU in ≤ 60 s on 2 cores.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gnss_io.log import write_log  # noqa: E402
from gnss_io.sim.presets import PRESETS  # noqa: E402
from gnss_io.sim.scenario import SimConfig, simulate  # noqa: E402


def bench(preset: str, duration_s: float, rate_hz: float, seed: int) -> dict:
    cfg = SimConfig(preset=preset, duration_s=duration_s, rate_hz=rate_hz, seed=seed)
    t0 = time.perf_counter()
    res = simulate(cfg)
    t1 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.mcap"
        write_log(path, res.log)
        t2 = time.perf_counter()
        size_mb = path.stat().st_size / 1e6
    obs = res.log.obs
    return {
        "simulate_s": t1 - t0, "write_s": t2 - t1, "total_s": t2 - t0,
        "epochs": obs.n_epochs, "obs": obs.n_obs, "imu": len(res.log.imu),
        "sats_above_mask": res.details.n_candidates / obs.n_epochs, "sats_received": obs.n_obs / obs.n_epochs,
        "nlos": float(np.mean(res.log.labels.nlos == 1)), "mb": size_mb,
    }


def nlos_table(duration_s: float, rate_hz: float, seeds: int) -> None:
    print(f"NLOS fraction (label 1) per preset and seed, {duration_s:g} s at {rate_hz:g} Hz\n")
    print("| preset | " + " | ".join(f"seed {s}" for s in range(seeds)) + " | mean | received sats/epoch | no-info (−1) |")
    print("|---" * (seeds + 4) + "|")
    for name in PRESETS:
        fr, neg, sats = [], [], []
        for seed in range(seeds):
            res = simulate(SimConfig(preset=name, duration_s=duration_s, rate_hz=rate_hz, seed=seed))
            lab = res.log.labels
            fr.append(float(np.mean(lab.nlos == 1)))
            neg.append(float(np.mean(lab.nlos == -1)))
            sats.append(res.log.obs.n_obs / res.log.obs.n_epochs)
        cells = " | ".join(f"{100 * f:.1f} %" for f in fr)
        print(f"| {name} | {cells} | **{100 * np.mean(fr):.1f} %** | {np.mean(sats):.1f} | {100 * np.mean(neg):.2f} % |",
              flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="urban", choices=list(PRESETS))
    p.add_argument("--duration", type=float, default=600.0)
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--nlos-table", action="store_true", help="measure the NLOS fraction of every preset")
    p.add_argument("--seeds", type=int, default=5, help="seeds per preset for --nlos-table")
    args = p.parse_args(argv)
    if args.nlos_table:
        nlos_table(args.duration, args.rate, args.seeds)
        return 0
    r = bench(args.preset, args.duration, args.rate, args.seed)
    print(f"fgo-sim benchmark: preset {args.preset}, {args.duration:g} s at {args.rate:g} Hz, seed {args.seed}")
    print(f"  epochs {r['epochs']}, observations {r['obs']} ({r['sats_received']:.1f} received of "
          f"{r['sats_above_mask']:.1f} satellites above the mask per epoch, {100 * r['nlos']:.1f} % NLOS), "
          f"IMU samples {r['imu']}, log {r['mb']:.1f} MB")
    print(f"  simulate {r['simulate_s']:.2f} s + write {r['write_s']:.2f} s = {r['total_s']:.2f} s")
    print(f"  real-time factor {args.duration / r['total_s']:.0f}x (requirement: ≤ 60 s, i.e. ≥ {args.duration / 60:.0f}x)")
    return 0 if r["total_s"] <= 60.0 * args.duration / 600.0 else 1


if __name__ == "__main__":
    sys.exit(main())
