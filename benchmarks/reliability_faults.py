"""Kill trials: every product of a killed run is the complete old or the complete new one.

    python benchmarks/reliability_faults.py              # 30 trials, seed 0
    python benchmarks/reliability_faults.py --trials 60 --seed 3 --json out.json

Each trial starts a real command (``fgo-run`` on a 20 s simulated urban drive, or
``fgo-sim`` writing one MCAP log) with the test hook ``FGO_FAULT_DELAY_S`` (the product
writer sleeps before each temporary and between the renames, so kills land in every phase),
and sends SIGTERM, SIGKILL or SIGINT at a seeded random moment: either anywhere in the run or
shortly after its first temporary appears (the write and commit phase). Trials run with
``--force`` over a complete older product set, without ``--force`` into a new folder, and
without ``--force`` over an old set (which must stay untouched). Some trials kill
``fgo-compare --jobs 2`` once its worker processes run and look for surviving workers.

After each kill the trial checks every final path against the bytes of the old set and of a
complete reference run (``summary.json``, which holds wall-clock times, by its identity: gate,
epochs, observations, exclusions, h_rmse), then does what the next run into the folder does
first (:meth:`plumbing.products.OutputSet.folder`: finish a killed commit, drop stale
temporaries) and checks the set again as a whole.

Counts returned by :func:`run_fault_trials` (``helper F2's benchmarks/bench_reliability.py``
prints them):

- ``trials``: trials run; ``old_or_new_ok``: trials whose every path was old or new (or absent
  where there was no old set) right after the kill *and* whose set was wholly old or wholly new
  after the repair, with no stale temporaries and, for a catchable signal, one
  ``interrupted`` line and no traceback;
- ``partial_outputs``: trials with a path that was neither (truncated, empty, mixed set after repair);
- ``overwrites``: trials without ``--force`` whose old set changed;
- ``orphans``: worker processes still alive 3 s after their parent was killed;
- ``stale_temps``: temporaries, journals, staging or lock files left after the repair;
- ``tracebacks``: trials whose stderr held a Python traceback;
- ``folders_left``: interrupted (SIGINT/SIGTERM) runs into a new folder that left the folder behind;
- ``internal_errors``: trials that ended in ``internal error`` (exit 2) instead of ``interrupted``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from plumbing.errors import OutputExistsError  # noqa: E402
from plumbing.products import OutputSet, is_temporary  # noqa: E402

BIN = Path(sys.executable).parent
RUN_FILES = ("trajectory.csv", "excluded.csv", "summary.json")
SPP_FILES = ("trajectory.csv", "residuals.csv", "summary.json")
FILES = {"run": RUN_FILES, "spp": SPP_FILES}
#: What identifies a complete summary.json (the rest holds wall-clock times).
SUMMARY_KEYS = {"run": ("gate", "epochs", "n_obs", "n_excluded", "h_rmse_m"),
                "spp": ("epochs", "epochs_solved", "n_used", "systems", "h_rmse_m")}
#: Arguments of the old and the new (trial) product of each folder-writing command.
OLD_ARGS = {"run": ["--gate", "raim"], "spp": ["--systems", "G"]}
NEW_ARGS = {"run": ["--gate", "passthrough"], "spp": []}
SIGNALS = (signal.SIGTERM, signal.SIGKILL, signal.SIGINT)
#: Seconds the writer sleeps before each temporary and between renames in the trials: long
#: enough that a kill often lands inside the write/commit phase, short enough for ~3 s trials.
FAULT_DELAY_S = 0.15


def _cmd(name: str) -> str:
    return str(BIN / name)


def _default_sigint() -> None:
    # In the child before exec: a caller started as a shell background job ignores SIGINT and
    # the commands would inherit (and rightly keep) that; the SIGINT trials need it delivered.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run(args: list[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(args, capture_output=True, text=True, **kw)


@dataclass(frozen=True)
class Fixture:
    """Inputs and the complete old/new products every trial is judged against."""

    root: Path
    log: Path                 # 20 s urban drive, the input of every trial
    old_sets: dict            # "run"/"spp" -> {name: bytes} of the old product set (OLD_ARGS)
    new_sets: dict            # "run"/"spp" -> {name: bytes} of a complete new set (NEW_ARGS)
    old_sim: bytes            # fgo-sim seed 3 log bytes (the old single-file product)
    new_sim: bytes            # fgo-sim seed 1 log bytes (what the trial writes)
    wall_s: dict              # "run"/"spp"/"sim" -> wall time of one complete trial run, s

def _sim(out: Path, seed: int, duration_s: float = 20.0, *, in_process: bool = False) -> None:
    args = ["--preset", "urban", "--duration", str(duration_s), "--seed", str(seed), "-o", str(out), "--no-progress",
            "--force"]
    if in_process:  # the same command without a process start (tests: seconds on a loaded machine)
        from gnss_io.sim.cli import main

        if main(args) != 0:
            raise RuntimeError("fgo-sim failed")
        return
    r = _run([_cmd("fgo-sim"), *args])
    if r.returncode != 0:
        raise RuntimeError(f"fgo-sim failed: {r.stderr.strip()}")


def _tool_args(tool: str, log: Path, out: Path, extra: list[str], force: bool) -> list[str]:
    base = [_cmd("fgo-run"), str(log), "--no-viewer", "--no-progress"] if tool == "run" else [_cmd("fgo-spp"), str(log)]
    return base + ["--out", str(out), *extra] + (["--force"] if force else [])


def _read_set(folder: Path, names: tuple[str, ...]) -> dict:
    return {n: (folder / n).read_bytes() for n in names if (folder / n).is_file()}


def make_fixture(root: Path, tools: tuple[str, ...] = ("run", "spp"), *, in_process: bool = False) -> Fixture:
    """Simulate the input and write the old and the reference new products (5-15 s).

    ``in_process``: run the commands' ``main`` here instead of as processes (faster; the wall
    times that bound the kill times then lack the process start, so add ~1.5 s each)."""
    root.mkdir(parents=True, exist_ok=True)
    log = root / "urban20.mcap"
    start_s = 1.5 if in_process else 0.0
    t0 = time.perf_counter()
    _sim(log, seed=1, in_process=in_process)
    wall = {"sim": time.perf_counter() - t0 + 2 * FAULT_DELAY_S + start_s}
    old_sets, new_sets = {}, {}
    for tool in tools:
        for sets, args, d in ((old_sets, OLD_ARGS[tool], root / f"{tool}_old"), (new_sets, NEW_ARGS[tool], root / f"{tool}_new")):
            t0 = time.perf_counter()
            argv = _tool_args(tool, log, d, args, force=True)
            if in_process:
                from evaluation.run_cli import main as run_main
                from gnss_io.cli import spp_main

                if (run_main if tool == "run" else spp_main)(argv[1:]) != 0:
                    raise RuntimeError(f"fgo-{tool} failed")
            else:
                r = _run(argv)
                if r.returncode != 0:
                    raise RuntimeError(f"fgo-{tool} failed: {r.stderr.strip()}")
            sets[tool] = _read_set(d, FILES[tool])
            # the trial run also sleeps FAULT_DELAY_S before the staging folder and between renames
            wall[tool] = time.perf_counter() - t0 + (len(FILES[tool]) + 1) * FAULT_DELAY_S + start_s
    old_sim = root / "old_sim.mcap"
    _sim(old_sim, seed=3, duration_s=2.0, in_process=in_process)
    return Fixture(root=root, log=log, old_sets=old_sets, new_sets=new_sets, old_sim=old_sim.read_bytes(),
                   new_sim=log.read_bytes(), wall_s=wall)


def _summary_identity(data: bytes, tool: str) -> tuple | None:
    """What identifies a complete summary.json (it also holds wall-clock times)."""
    try:
        d = json.loads(data)
        return tuple(json.dumps(d.get(k)) for k in SUMMARY_KEYS[tool]) + (d["epochs"],)
    except (ValueError, KeyError, TypeError):
        return None  # truncated or empty: not a complete product


def _state(name: str, data: bytes | None, old: dict, new: dict, tool: str) -> str:
    """'old', 'new', 'absent' or 'bad' for one final path."""
    if data is None:
        return "absent"
    if name in old and data == old[name]:
        return "old"
    if name == "summary.json":
        ident = _summary_identity(data, tool)
        return "new" if ident is not None and ident == _summary_identity(new[name], tool) else "bad"
    return "new" if data == new.get(name) else "bad"


def _leftovers(folder: Path) -> list[str]:
    if not folder.is_dir():
        return []
    return [p.name for p in folder.iterdir() if is_temporary(p.name) or p.name.endswith(".lock")]


def _wait_first_temp(proc: subprocess.Popen, folder: Path, timeout_s: float) -> bool:
    t_end = time.perf_counter() + timeout_s
    while time.perf_counter() < t_end and proc.poll() is None:
        try:
            if any(is_temporary(n) for n in os.listdir(folder)):
                return True
        except FileNotFoundError:
            pass
        time.sleep(0.01)
    return False


def _children(pid: int) -> list[int]:
    import psutil

    try:
        return [c.pid for c in psutil.Process(pid).children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def _alive(pid: int) -> bool:
    import psutil

    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _one_trial(fx: Fixture, i: int, kind: str, sig: int, phase: str, t_kill_s: float, work: Path) -> dict:
    """One kill trial; returns its findings (see the module doc)."""
    env = {**os.environ, "FGO_FAULT_DELAY_S": str(FAULT_DELAY_S)}
    found = dict(ok=False, partial=False, overwrite=False, stale=0, traceback=False, folder_left=False,
                 rc=None, kind=kind, signal=signal.Signals(sig).name, phase=phase, t_kill_s=round(t_kill_s, 3))
    tool, mode = kind.split("_", 1)
    folder_kind = tool in ("run", "spp")
    if folder_kind:
        out = work / f"trial{i:03d}"
        force = mode == "force"
        had_old = mode in ("force", "noforce_old")
        if had_old:
            out.mkdir(parents=True)
            for n, b in fx.old_sets[tool].items():
                (out / n).write_bytes(b)
        proc = subprocess.Popen(_tool_args(tool, fx.log, out, NEW_ARGS[tool], force), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, env=env, preexec_fn=_default_sigint)
        names = FILES[tool]
        watch, old, new = out, (fx.old_sets[tool] if had_old else {}), fx.new_sets[tool]
    else:  # sim_force: one MCAP log over an older one
        out = work / f"trial{i:03d}.mcap"
        out.write_bytes(fx.old_sim)
        had_old, force = True, True
        proc = subprocess.Popen([_cmd("fgo-sim"), "--preset", "urban", "--duration", "20", "--seed", "1", "-o",
                                 str(out), "--no-progress", "--force"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, env=env, preexec_fn=_default_sigint)
        watch, names, old, new = work, (out.name,), {out.name: fx.old_sim}, {out.name: fx.new_sim}
    t0 = time.perf_counter()
    if phase == "write":
        _wait_first_temp(proc, watch, timeout_s=30.0)
    delay = t_kill_s - (time.perf_counter() - t0) if phase == "any" else t_kill_s
    if delay > 0:
        time.sleep(delay)
    if proc.poll() is None:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    found["rc"] = proc.returncode
    found["traceback"] = "Traceback" in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    found["stderr_tail"] = lines[-2:]
    found["internal_error"] = proc.returncode == 2 or any(": internal error: " in ln for ln in lines)
    prog = f"fgo-{tool}"
    clean_signal_exit = True
    if proc.returncode in (130, 143):
        clean_signal_exit = lines.count(f"{prog}: interrupted") == 1

    folder = out if folder_kind else work
    states = {n: _state(n, (folder / n).read_bytes() if (folder / n).is_file() else None, old, new, tool)
              for n in names}
    per_path_ok = all(s in ("old", "new") or (s == "absent" and not had_old) for s in states.values())
    if mode == "noforce_old" and any(s != "old" for s in states.values()):
        found["overwrite"] = True
    if (not had_old and sig != signal.SIGKILL and proc.returncode in (130, 143) and out.exists()
            and not any((out / n).exists() for n in names)):
        found["folder_left"] = True
    # What the next run into this output does first: finish a killed commit, drop stale temporaries.
    try:
        outs = OutputSet(force=False)
        if folder_kind:
            if out.exists():
                outs.folder(out, list(names))
        else:
            outs.file(out)
    except OutputExistsError:
        pass
    after = {n: _state(n, (folder / n).read_bytes() if (folder / n).is_file() else None, old, new, tool)
             for n in names}
    kinds_after = set(after.values())
    whole = len(kinds_after) == 1 and (kinds_after <= {"old", "new"} or (kinds_after == {"absent"} and not had_old))
    left = [n for n in _leftovers(folder) if folder_kind or out.name in n or n.startswith(".fgo-commit")]
    found["stale"] = len(left)
    found["partial"] = not (per_path_ok and whole)
    found["states"] = states
    found["after"] = after
    found["ok"] = (per_path_ok and whole and not left and not found["traceback"] and clean_signal_exit
                   and not found["overwrite"] and not found["folder_left"] and not found["internal_error"])
    return found


def compare_orphan_trial(log: Path, out: Path, sig: int, *, gates: str = "passthrough,raim",
                         wait_children_s: float = 40.0) -> dict:
    """Start ``fgo-compare --jobs 2``, kill it with ``sig`` once its workers run; count survivors.

    ``log`` must be big enough for fgo-compare to use workers (≥ 2000 epochs × gates)."""
    proc = subprocess.Popen([_cmd("fgo-compare"), str(log), "--gates", gates, "--jobs", "2",
                             "--out", str(out), "--force"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_default_sigint)
    kids: list[int] = []
    t_end = time.perf_counter() + wait_children_s
    while time.perf_counter() < t_end and proc.poll() is None:
        kids = [k for k in _children(proc.pid) if _alive(k)]
        if len(kids) >= 2:  # the spawned workers (plus multiprocessing's resource tracker)
            break
        time.sleep(0.05)
    time.sleep(0.5)  # let the workers get into their jobs
    kids = sorted(set(kids) | set(_children(proc.pid)))
    if proc.poll() is None:
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    t_end = time.perf_counter() + 3.0
    alive = [k for k in kids if _alive(k)]
    while alive and time.perf_counter() < t_end:
        time.sleep(0.1)
        alive = [k for k in kids if _alive(k)]
    for k in alive:  # do not leave them to the machine
        with _suppress():
            os.kill(k, signal.SIGKILL)
    return {"children": len(kids), "orphans": len(alive), "rc": proc.returncode, "traceback": "Traceback" in err,
            "stderr": err.strip().splitlines()[-3:]}


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return exc[0] is not None and issubclass(exc[0], OSError)


def run_fault_trials(n: int = 30, *, seed: int = 0, workdir: Path | None = None, compare_every: int = 10,
                     kinds: tuple[str, ...] = ("run_force", "spp_force", "run_new", "spp_new", "run_noforce_old",
                                               "sim_force"),
                     fixture: Fixture | None = None, verbose: bool = False) -> dict:
    """``n`` seeded kill trials (module doc); returns the counts.

    ``compare_every``: every k-th trial kills ``fgo-compare --jobs 2`` instead and counts its
    surviving workers (0: never). ``kinds``: ``<tool>_<mode>`` with tool ``run``/``spp``
    (a folder of products) or ``sim`` (one MCAP log) and mode ``force`` (over an old set),
    ``new`` (no old set, no ``--force``) or ``noforce_old`` (over an old set, no ``--force``).
    The work folder is removed afterwards unless given.
    """
    rng = np.random.default_rng(seed)
    own = workdir is None
    root = Path(tempfile.mkdtemp(prefix="fgo_faults_")) if own else Path(workdir)
    counts = dict(trials=0, old_or_new_ok=0, partial_outputs=0, overwrites=0, orphans=0, stale_temps=0,
                  tracebacks=0, folders_left=0, internal_errors=0)
    details = []
    try:
        tools = tuple(sorted({k.split("_")[0] for k in kinds} - {"sim"}))
        fx = fixture or make_fixture(root / "fixture", tools)
        work = root / "trials"
        work.mkdir(parents=True, exist_ok=True)
        big = None
        for i in range(n):
            sig = int(SIGNALS[i % len(SIGNALS)])
            if compare_every and i % compare_every == compare_every - 1:
                if big is None:
                    big = root / "urban110.mcap"  # 1101 epochs x 2 gates: enough for workers
                    _sim(big, seed=2, duration_s=110.0)
                res = compare_orphan_trial(big, work / f"cmp{i:03d}", sig)
                counts["trials"] += 1
                counts["orphans"] += res["orphans"]
                counts["tracebacks"] += int(res["traceback"])
                counts["old_or_new_ok"] += int(res["orphans"] == 0 and not res["traceback"])
                details.append({"kind": "compare", "signal": signal.Signals(sig).name, **res})
                continue
            kind = kinds[int(rng.integers(len(kinds)))]
            phase = "write" if rng.random() < 0.5 else "any"
            wall = fx.wall_s[kind.split("_")[0]]
            t_kill = float(rng.uniform(0.0, 1.0) if phase == "write" else rng.uniform(0.05, wall))
            res = _one_trial(fx, i, kind, sig, phase, t_kill, work)
            counts["trials"] += 1
            counts["old_or_new_ok"] += int(res["ok"])
            counts["partial_outputs"] += int(res["partial"])
            counts["overwrites"] += int(res["overwrite"])
            counts["stale_temps"] += res["stale"]
            counts["tracebacks"] += int(res["traceback"])
            counts["folders_left"] += int(res["folder_left"])
            counts["internal_errors"] += int(res["internal_error"])
            details.append(res)
            if verbose:
                print(f"trial {i:2d}: {res['kind']:<16} {res['signal']:<8} {res['phase']:<5} t={res['t_kill_s']:.2f}s "
                      f"rc={res['rc']} ok={res['ok']} {res['states']} -> {res['after']} {res['stderr_tail']}",
                      file=sys.stderr)
    finally:
        if own:
            shutil.rmtree(root, ignore_errors=True)
    counts["details"] = details
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--compare-every", type=int, default=10, help="every k-th trial kills fgo-compare --jobs 2")
    ap.add_argument("--json", type=Path, help="also write the counts and per-trial details here")
    ap.add_argument("-v", "--verbose", action="store_true", help="one line per trial")
    a = ap.parse_args()
    t0 = time.perf_counter()
    res = run_fault_trials(a.trials, seed=a.seed, compare_every=a.compare_every, verbose=a.verbose)
    wall = time.perf_counter() - t0
    for k in ("trials", "old_or_new_ok", "partial_outputs", "overwrites", "orphans", "stale_temps", "tracebacks",
              "folders_left", "internal_errors"):
        print(f"{k:<16} {res[k]}")
    kinds: dict[str, int] = {}
    for d in res["details"]:
        key = f"{d['kind']}/{d['signal']}"
        kinds[key] = kinds.get(key, 0) + 1
    print("trials by kind/signal: " + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())))
    print(f"wall {wall:.0f} s")
    if a.json:
        a.json.write_text(json.dumps(res, indent=2, default=str) + "\n")


if __name__ == "__main__":
    main()
