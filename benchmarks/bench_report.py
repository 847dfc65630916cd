"""Benchmark of ``fgo-compare``: one process against two worker processes, and the acceptance
figure of issue 6 (attn_lstm against passthrough on simulated deep_urban drives).

    python benchmarks/bench_report.py                        # seeds 501-503, 300 s, GPS + Galileo
    python benchmarks/bench_report.py --seeds 501 --duration 120 --gates passthrough,raim,oracle

For every drive it prints the comparison table (the same as ``comparison.md``) and the wall
time of the whole comparison with ``--jobs 1`` and ``--jobs 2`` (the gate runs are
independent, so two workers on two free cores should take about half the time; other load on
the machine shows up here). Gates that cannot run (a learned gate without its shipped model)
are skipped with a note.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from evaluation.compare import DEFAULT_GATES, compare_gates, comparison_table_md, resolve_gates  # noqa: E402
from gnss_io.sim.scenario import SimConfig, simulate  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="501,502,503", help="simulator seeds (default %(default)s)")
    p.add_argument("--duration", type=float, default=300.0, help="seconds per drive (default %(default)s)")
    p.add_argument("--rate", type=float, default=1.0, help="GNSS rate, Hz (default %(default)s)")
    p.add_argument("--systems", default="GE", help="constellations (default %(default)s)")
    p.add_argument("--gates", default=",".join(DEFAULT_GATES + ("oracle",)), help="gates (default %(default)s)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    rows = []
    for seed in (int(s) for s in args.seeds.split(",")):
        log = simulate(SimConfig(preset="deep_urban", duration_s=args.duration, seed=seed, rate_hz=args.rate,
                                 systems=tuple(args.systems))).log
        specs, skipped = resolve_gates(tuple(args.gates.split(",")), explicit=False, log=log)
        walls = {}
        for jobs in (1, 2):
            t0 = time.perf_counter()
            comp = compare_gates(log, specs, jobs=jobs, log_path=f"deep_urban_s{seed}")
            walls[jobs] = time.perf_counter() - t0
        print(f"\n## deep_urban seed {seed}, {args.duration:g} s at {args.rate:g} Hz, {args.systems}\n")
        print(comparison_table_md(comp), end="")
        for n, why in skipped:
            print(f"skipped {n}: {why}")
        print(f"\nwall: --jobs 1 {walls[1]:.1f} s, --jobs 2 {walls[2]:.1f} s (speed-up {walls[1] / walls[2]:.2f})")
        if "attn_lstm" in comp.keys:
            pt, at = comp.run("passthrough").summary, comp.run("attn_lstm").summary
            rows.append((seed, pt.h_rmse_m, at.h_rmse_m, pt.diverged, at.diverged))
    if rows:
        print("\n| seed | passthrough h_rmse m | attn_lstm h_rmse m | ratio | passthrough diverged | attn_lstm diverged |")
        print("|---|---:|---:|---:|---|---|")
        for seed, a, b, da, db in rows:
            print(f"| {seed} | {a:.2f} | {b:.2f} | {b / a:.2f} | {da} | {db} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
