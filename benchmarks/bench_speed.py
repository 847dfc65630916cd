"""Speed at a real receiver's load (issue 11, "What this must show"), side by side with ``fgo-spp``.

Simulated ``urban`` drives at 10 Hz with all four constellations (GPS, GLONASS, Galileo,
BeiDou; ~27 observations per epoch after the 10° mask) and a 100 Hz IMU, made once with
``fgo-sim`` (seed 1) into ``--workdir`` and reused. Every figure comes from one run of this
script, so the numbers share the machine's load of that moment:

- 600 s: ``fgo-run --gate passthrough`` and ``--gate attn_lstm``: realtime factor (log duration /
  the smoother's own ``wall_s``, and / its CPU time ``cpu_s``), and the whole command (process
  start to exit: start-up, reading, writing) beside the smoother's own time; ``fgo-spp`` on the
  same log the same way.
- 60 / 600 / 3600 s (``--durations``): passthrough time per epoch and peak memory (max RSS); a
  short drive runs until its runs add up to ``--min-own-s`` (6 s: the 60 s drive ~11 times).
- every figure for each ``--key-intervals`` value (``fgo-run --key-interval``; ``auto``, the
  default, is 0.5 on these logs, which declare a lever arm: 4 of 5 epochs carried onto key
  states; 0 makes states at every epoch, docs/fgo.md "Key states").
- ``--profile``: where the time of each 600 s ``fgo-run`` goes, sampled by py-spy (CPU samples
  of the process, shares of its total; ``pip install py-spy``), grouped as in docs/fgo.md.

On a shared machine wall seconds follow the other jobs; CPU seconds (user + system of the
process) are the fairer figure, and the tables give both. Each command runs ``--repeat`` times
(3) and the run with the median own time is printed. The project is byte-compiled first
(``compileall``), as a first run does wherever Python writes bytecode. The smoother's own CPU
seconds are its process's: a worker process's (attn_lstm's model calls, the rest of the epoch
stream) count in the command's CPU seconds only.

    python benchmarks/bench_speed.py --workdir out/bench_speed [--durations 60,600,3600] [--profile]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

SPEED_GATES = ("passthrough", "attn_lstm")
SPEED_DURATION_S = 600.0


def _bin(name: str) -> str:
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


@dataclass(frozen=True)
class Proc:
    """One finished command: wall and CPU seconds (user + system), peak RSS in MB."""

    wall_s: float
    cpu_s: float
    max_rss_mb: float


def _run(cmd: Sequence[str]) -> Proc:
    """Run ``cmd`` to its end (its own rusage: os.wait4, not the children's running total)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(list(cmd), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env={**os.environ, "MPLBACKEND": "Agg"})
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    err = p.stderr.read().decode(errors="replace") if p.stderr else ""
    if p.returncode != 0:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        raise SystemExit(f"{' '.join(cmd)} failed ({p.returncode}): {lines[-1] if lines else ''}")
    return Proc(wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 1024.0)


def simulated_log(work: Path, duration_s: float) -> Path:
    """The urban drive of ``duration_s`` (made once: fgo-sim, seed 1, 10 Hz, GECR)."""
    log = work / f"urban_{duration_s:g}s.mcap"
    if not log.exists():
        _run([_bin("fgo-sim"), "--preset", "urban", "--duration", f"{duration_s:g}", "--seed", "1",
              "--rate", "10", "--systems", "GECR", "--no-progress", "-o", str(log)])
    return log


#: times each command runs at least; its figures are those of the run with the median own time
#: (peak memory: the largest of the runs), so that one slow minute of a shared machine does not decide
REPEAT = 3
#: a short command runs until its runs' own times add up to this, s (at most MAX_RUNS runs): one
#: 0.55 s run of the 60 s drive moves by ±10 % with the machine's load, a median of 3 such runs
#: by nearly as much (as timeit's autorange, more samples where each is short)
MIN_OWN_S = 6.0
MAX_RUNS = 15


def _median_run(runs: list[tuple[Proc, dict]], own: str) -> tuple[Proc, dict]:
    runs = sorted(runs, key=lambda r: r[1][own])
    proc, s = runs[len(runs) // 2]
    return Proc(proc.wall_s, proc.cpu_s, max(r[0].max_rss_mb for r in runs)), s


def _repeated(cmd: Sequence[str], out: Path, own: str, repeat: int, min_own_s: float = 0.0) -> tuple[Proc, dict]:
    """``cmd`` (writing ``out``/summary.json) ``repeat`` times, and more (up to ``MAX_RUNS``) until
    the runs' ``own`` seconds add up to ``min_own_s``: the run with the median ``own``; the
    summary gets ``bench_runs``, the number of runs."""
    runs: list[tuple[Proc, dict]] = []
    while len(runs) < repeat or (sum(r[1][own] for r in runs) < min_own_s and len(runs) < max(MAX_RUNS, repeat)):
        proc = _run(cmd)
        runs.append((proc, json.loads((out / "summary.json").read_text())))
    proc, s = _median_run(runs, own)
    return proc, {**s, "bench_runs": len(runs)}


def fgo_run(log: Path, gate: str, out: Path, prefix: Sequence[str] = (), key_interval_s: str = "auto",
            repeat: int = 1, min_own_s: float = 0.0) -> tuple[Proc, dict]:
    return _repeated([*prefix, _bin("fgo-run"), "--gate", gate, str(log), "--out", str(out), "--no-viewer",
                      "--no-progress", "--force", "--key-interval", key_interval_s], out, "wall_s", repeat,
                     min_own_s)


def fgo_spp(log: Path, out: Path, repeat: int = 1) -> tuple[Proc, dict]:
    return _repeated([_bin("fgo-spp"), str(log), "--out", str(out), "--force"], out, "solve_s", repeat)


def compile_project() -> None:
    """Byte-compile the project once, as a first import does wherever Python writes bytecode:
    where ``PYTHONDONTWRITEBYTECODE`` is set (as on this machine) every command would otherwise
    compile ~40 modules again (~0.1 s of its start-up)."""
    root = Path(__file__).resolve().parents[1]
    pkgs = [str(root / d) for d in ("fgo", "gnss_io", "gate", "epochs", "evaluation", "plumbing") if (root / d).is_dir()]
    subprocess.run([sys.executable, "-m", "compileall", "-q", *pkgs], check=False, stdout=subprocess.DEVNULL)


# ------------------------------------------------------------------------------ profile
#: Profile groups: a sample goes to the first group one of whose names appears in its stack.
PROFILE_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("GTSAM: ISAM2 update", ("FixedLagEngine.update", "IflEngine.update")),
    ("GTSAM: marginalise leaves", ("FixedLagEngine.marginalize",)),
    ("GTSAM: read estimates", ("_read_state",)),
    ("factors: pseudorange", ("add_pseudorange_factors",)),
    ("factors: Doppler", ("add_doppler_factors",)),
    ("factors: clock model", ("clock_dynamics_factors",)),
    ("IMU preintegration, prediction", ("FgoEstimator.predict", "FgoEstimator._preintegrate")),
    ("gate (decide)", ("check_decision", ".decide ")),
    ("smoother: other per-epoch Python", ("FgoEstimator.",)),
    ("epoch stream (single point, geometry)", ("epoch_stream", "EpochStream.")),
    ("run loop (fgo.run)", ("run_fgo",)),
    ("reading the log", ("read_log",)),
    ("writing results, summary", ("write_outputs", "summarize")),
    ("start-up: imports, options, gate and model", ("_find_and_load", "from_args", "make_gate", "build_parser")),
)


def profile_shares(raw: Path) -> dict[str, float]:
    """Shares (%) of py-spy's raw samples (``-f raw``: ``frame;frame;... count`` per line) per group."""
    counts: collections.Counter[str] = collections.Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack:
            continue
        total += int(n)
        for name, needles in PROFILE_GROUPS:
            if any(nd in stack for nd in needles):
                counts[name] += int(n)
                break
        else:
            counts["other"] += int(n)
    return {name: 100.0 * counts[name] / max(total, 1) for name, _ in (*PROFILE_GROUPS, ("other", ()))}


def profile(log: Path, gate: str, work: Path) -> dict[str, float] | None:
    spy = shutil.which("py-spy") or (Path(sys.executable).parent / "py-spy")
    if not Path(spy).exists():
        print("py-spy not installed (pip install py-spy): no profile", file=sys.stderr)
        return None
    raw = work / f"profile_{gate}.txt"
    fgo_run(log, gate, work / f"profile_{gate}", prefix=[str(spy), "record", "-r", "100", "-f", "raw", "-o", str(raw),
                                                           "--"])
    return profile_shares(raw)


# ------------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", type=Path, default=None, help="logs and results (kept; default: a temp dir)")
    p.add_argument("--durations", default="60,600,3600", help="drive lengths for the per-epoch table, s")
    p.add_argument("--profile", action="store_true", help="also profile the 600 s runs with py-spy")
    p.add_argument("--json", type=Path, default=None, help="write every figure here")
    p.add_argument("--key-intervals", default="auto,0",
                   help="fgo-run --key-interval values to time, s or auto (auto, the default: 0.5 on these logs; "
                        "0: states at every epoch)")
    p.add_argument("--repeat", type=int, default=REPEAT,
                   help=f"runs of each command; the median run's figures are printed (default {REPEAT})")
    p.add_argument("--min-own-s", type=float, default=MIN_OWN_S,
                   help=f"per drive length: run more (up to {MAX_RUNS}) until the runs' own times add up to this "
                        f"many seconds (default {MIN_OWN_S:g}; 0: --repeat runs)")
    args = p.parse_args(argv)
    repeat = max(1, args.repeat)
    compile_project()
    kis = [k.strip() if k.strip() == "auto" else f"{float(k):g}" for k in args.key_intervals.split(",") if k.strip()]
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_speed_"))
    work.mkdir(parents=True, exist_ok=True)
    durations = [float(d) for d in args.durations.split(",") if d.strip()]
    out: dict = {"speed": [], "length": [], "profile": {}}

    log = simulated_log(work, SPEED_DURATION_S)
    rows = []
    proc, s = fgo_spp(log, work / "spp_600", repeat)
    rows.append(("fgo-spp", proc, s["solve_s"], None, s))  # its own time: the solution, not reading
    for ki in kis:
        for gate in SPEED_GATES:
            proc, s = fgo_run(log, gate, work / f"run_600_{gate}_k{ki}", key_interval_s=ki, repeat=repeat)
            rows.append((f"fgo-run --gate {gate} --key-interval {ki}", proc, s["wall_s"], s["timings_s"]["cpu_s"], s))
    print(f"\n600 s urban, 10 Hz, GECR, 100 Hz IMU ({log.name}): realtime factor = duration / time "
          f"(each command run {repeat}x: the median run)")
    print("| command | obs/epoch | own wall s | own CPU s | RTF wall | RTF CPU | command wall s | command CPU s "
          "| command / own (wall) | (CPU) | peak RSS MB | summary command_s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, proc, own_wall, own_cpu, s in rows:
        obs_ep = s["n_obs"] / s["epochs"]
        rtf_w = SPEED_DURATION_S / own_wall
        rtf_c = SPEED_DURATION_S / own_cpu if own_cpu else float("nan")
        ratio_c = proc.cpu_s / own_cpu if own_cpu else float("nan")
        print(f"| {name} | {obs_ep:.1f} | {own_wall:.1f} | {own_cpu or float('nan'):.1f} | {rtf_w:.0f} | {rtf_c:.0f} "
              f"| {proc.wall_s:.1f} | {proc.cpu_s:.1f} | {proc.wall_s / own_wall:.2f} | {ratio_c:.2f} "
              f"| {proc.max_rss_mb:.0f} | {s.get('command_s', float('nan')):.1f} |")
        out["speed"].append({"command": name, "own_wall_s": own_wall, "own_cpu_s": own_cpu, **asdict(proc)})

    print("\nfgo-run --gate passthrough per drive length (time per epoch: the smoother's own, the median of "
          "`runs`; of it, the epoch stream's part: `timings_s.spp_s`, in this process or waited for; peak RSS of "
          "the command)")
    print("| --key-interval | duration s | epochs | runs | own wall ms/epoch | of it stream | own CPU ms/epoch "
          "| command wall s | peak RSS MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for ki in kis:
        per_epoch = []
        for d in durations:
            lg = simulated_log(work, d)
            proc, s = fgo_run(lg, "passthrough", work / f"run_{d:g}_passthrough_k{ki}", key_interval_s=ki,
                              repeat=repeat, min_own_s=args.min_own_s)
            n = s["epochs"]
            per_epoch.append(s["wall_s"] / n)
            print(f"| {ki} | {d:g} | {n} | {s['bench_runs']} | {1e3 * s['wall_s'] / n:.2f} "
                  f"| {1e3 * s['timings_s']['spp_s'] / n:.2f} | {1e3 * s['timings_s']['cpu_s'] / n:.2f} "
                  f"| {proc.wall_s:.1f} | {proc.max_rss_mb:.0f} |")
            out["length"].append({"key_interval_s": ki, "duration_s": d, "epochs": n, "runs": s["bench_runs"],
                                  "own_wall_s": s["wall_s"], "own_cpu_s": s["timings_s"]["cpu_s"],
                                  "stream_s": s["timings_s"]["spp_s"], **asdict(proc)})
        if len(per_epoch) > 1:
            print(f"\n--key-interval {ki}: slowest / fastest time per epoch {max(per_epoch) / min(per_epoch):.2f} "
                  f"(issue 11: within ±20 % of each other)")

    if args.profile:
        for gate in SPEED_GATES:
            shares = profile(log, gate, work)
            if shares is None:
                break
            out["profile"][gate] = shares
        if out["profile"]:
            gates = list(out["profile"])
            print("\nwhere the time goes (py-spy samples of the whole 600 s command, % of its samples)")
            print("| part | " + " | ".join(gates) + " |")
            print("|---|" + "---|" * len(gates))
            for name in out["profile"][gates[0]]:
                print(f"| {name} | " + " | ".join(f"{out['profile'][g][name]:.1f}" for g in gates) + " |")
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
