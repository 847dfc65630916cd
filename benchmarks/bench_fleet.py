"""Many logs × gates through ``fgo-compare``: sequential vs 2 local workers vs a local Ray cluster.

12 simulated deep_urban drives (1 Hz, all constellations, seeds 801–812) × 4 gates
(passthrough, raim, xgboost, attn_lstm) = 48 runs, each ``fgo-compare`` a process of its own
(the wall time is the whole command: start-up, reading, the runs, writing every output):

1. ``--jobs 1``: every run in the command's own process, one after the other;
2. ``--jobs 2``: two local worker processes (the default);
3. ``--ray local``: a 2-CPU Ray cluster started by the command.

Prints the wall times, their ratio (issue 11 asks ≤ 0.6 for 2 workers against sequential), the
machine's load average before and after each (the machine is shared; with the kernel's
autogroup scheduling all processes of one session share one session's CPU, so on a machine
kept busy by other sessions two workers cannot get more CPU than one), and whether the 48
summaries (without their timing fields, :data:`evaluation.fleet.TIMING_KEYS`) and the 48
``trajectory.csv`` / ``excluded.csv`` files are identical between the three.

    nice -n 5 .venv/bin/python benchmarks/bench_fleet.py            # ~10 min on 2 cores
    nice -n 5 .venv/bin/python benchmarks/bench_fleet.py --duration 60 --logs 4   # quick look
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from evaluation.fleet import comparable_summary  # noqa: E402

GATES = "passthrough,raim,xgboost,attn_lstm"
BIN = Path(sys.executable).parent


def simulate(work: Path, n: int, duration_s: float) -> Path:
    """``n`` drives (skipped when present) and their manifest."""
    paths = []
    for k in range(n):
        p = work / f"deep_{801 + k}.mcap"
        if not p.exists():
            subprocess.run([str(BIN / "fgo-sim"), "--preset", "deep_urban", "--duration", str(duration_s), "--rate", "1",
                            "--seed", str(801 + k), "--no-progress", "-o", str(p)], check=True,
                           stdout=subprocess.DEVNULL)
        paths.append(p)
    man = work / "drives.txt"
    man.write_text("# bench_fleet drives\n" + "\n".join(p.name for p in paths) + "\n")
    return man


def run(label: str, man: Path, out: Path, extra: list[str]) -> dict:
    cmd = [str(BIN / "fgo-compare"), "--manifest", str(man), "--gates", GATES, "--out", str(out), "--force",
           "--no-progress", *extra]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    load1 = os.getloadavg()[0]
    if proc.returncode != 0:
        raise SystemExit(f"{label}: fgo-compare failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
    print(f"{label}: {wall:.1f} s (load {load0:.1f} -> {load1:.1f}): {' '.join(cmd[1:])}", flush=True)
    return {"label": label, "out": out, "wall_s": wall, "load_before": load0, "load_after": load1,
            "fleet": json.loads((out / "fleet.json").read_text())}


def same_results(a: Path, b: Path, fa: dict, fb: dict) -> tuple[int, int, int]:
    """(equal summaries, identical trajectory.csv, identical excluded.csv) over every log × gate."""
    n_sum = n_traj = n_excl = 0
    for name, entry in fa["logs"].items():
        for g, s in entry["gates"].items():
            n_sum += comparable_summary(s) == comparable_summary(fb["logs"][name]["gates"][g])
            n_traj += filecmp.cmp(a / name / g / "trajectory.csv", b / name / g / "trajectory.csv", shallow=False)
            n_excl += filecmp.cmp(a / name / g / "excluded.csv", b / name / g / "excluded.csv", shallow=False)
    return n_sum, n_traj, n_excl


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--logs", type=int, default=12, help="simulated drives (default %(default)s)")
    ap.add_argument("--duration", type=float, default=180.0, help="seconds per drive (default %(default)s)")
    ap.add_argument("--work", type=Path, help="folder for drives and outputs (default: a temporary one)")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray run")
    ap.add_argument("--repeat", type=int, default=1,
                    help="run sequential and 2 workers this many times, alternating (a shared machine's load drifts); "
                         "the ratio is of the fastest of each (default %(default)s)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_fleet_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    man = simulate(work, args.logs, args.duration)
    print(f"simulated {args.logs} drives of {args.duration:g} s in {time.perf_counter() - t0:.1f} s ({work})", flush=True)
    seqs, pools = [], []
    for k in range(max(1, args.repeat)):
        tag = f", run {k + 1}" if args.repeat > 1 else ""
        seqs.append(run(f"sequential (--jobs 1){tag}", man, work / f"seq{k + 1}", ["--jobs", "1"]))
        pools.append(run(f"2 local workers (--jobs 2){tag}", man, work / f"pool{k + 1}", ["--jobs", "2"]))
    rows = [r for pair in zip(seqs, pools) for r in pair]
    if not args.no_ray:
        rows.append(run("Ray, local 2-CPU cluster (--ray local)", man, work / "ray", ["--ray", "local"]))
    seq, pool = min(seqs, key=lambda r: r["wall_s"]), min(pools, key=lambda r: r["wall_s"])
    n_runs = pool["fleet"]["jobs"]
    print()
    print(f"{args.logs} simulated deep_urban drives ({args.duration:g} s, 1 Hz) x 4 gates ({GATES}) = {n_runs} runs, "
          f"{os.cpu_count()} cores")
    print()
    print("| executor | wall s | vs sequential | load avg before → after | summaries equal to the first 2-worker run's | "
          "trajectory.csv identical | excluded.csv identical |")
    print("|---|---:|---:|---|---:|---:|---:|")
    for r in rows:  # every run against the first 2-worker run
        eq = same_results(pools[0]["out"], r["out"], pools[0]["fleet"], r["fleet"])
        print(f"| {r['label']} | {r['wall_s']:.1f} | {r['wall_s'] / seq['wall_s']:.2f} | "
              f"{r['load_before']:.1f} → {r['load_after']:.1f} | {eq[0]}/{n_runs} | {eq[1]}/{n_runs} | {eq[2]}/{n_runs} |")
        r["equal_to_first_pool_run"] = {"summaries": eq[0], "trajectories": eq[1], "excluded": eq[2], "runs": n_runs}
    ratio = pool["wall_s"] / seq["wall_s"]
    print()
    print(f"2 workers / sequential (fastest of each) = {ratio:.2f} (issue 11: <= 0.6): {'met' if ratio <= 0.6 else 'NOT met'}"
          f"; runs' own time (fleet.json wall_s, with the folders written meanwhile): {pool['fleet']['wall_s']:.1f} / {seq['fleet']['wall_s']:.1f} s")
    if args.json:
        args.json.write_text(json.dumps([{k: (str(v) if k == "out" else v) for k, v in r.items() if k != "fleet"}
                                         for r in rows], indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
