"""The bad-input matrix of issue 15, counted: ``python benchmarks/bench_reliability.py``.

Runs every case that ``tests/test_reliability.py`` generates (the same code: it is imported)
in this process and prints one table: inputs tried, clean errors, accepted partial inputs
(the documented warnings), internal errors, accepted-bad (exit 0 on bad input), tracebacks,
partial outputs (files left behind), messy (exit 1 but not exactly one ``fgo-xxx: error:``
line) and errors that do not name what they should — per command and in total. With
``benchmarks/reliability_faults.py`` present (helper F1's kill trials) its counts (trials,
old-or-new products, partial outputs, overwrites, orphans) are printed in the same table.

Options: ``--only PREFIX`` (e.g. ``fgo-run/model``), ``--list`` (the failing cases with their
stderr), ``--json PATH``, ``--fault-trials N`` (0: skip them; default 30), ``--workdir DIR``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
# tests/test_reliability.py imports its conftest as pytest does (tests/ on the path)
sys.path.insert(1, str(REPO_ROOT / "tests"))

VERDICTS = ("clean", "traceback", "internal", "accepted", "warned", "partial", "messy", "words")


def _shared_data() -> Path:
    return Path(os.environ.get("FGO_SHARED_DATA", REPO_ROOT.parent / "shared" / "data"))


def run_matrix(workdir: Path, only: str = "") -> tuple[list, dict]:
    """(outcomes with verdicts, {command: Counter of verdicts}) of the matrix."""
    from tests.test_reliability import ACCEPTED_PARTIAL, build_cases, build_workspace, run_case

    os.environ.setdefault("FGO_CACHE_DIR", str(workdir / "fgo_cache"))
    t0 = time.perf_counter()
    ws = build_workspace(workdir, _shared_data())
    print(f"workspace built in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    results = []
    per_cmd: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    cases = [c for c in build_cases() if c.id.startswith(only)]
    for i, case in enumerate(cases):
        outcome = run_case(case, ws)
        verdict = outcome.verdict(case)
        results.append((case, outcome, verdict))
        per_cmd[case.cmd]["tried"] += 1
        per_cmd[case.cmd][verdict if not (verdict == "clean" and case.id in ACCEPTED_PARTIAL) else "partial_ok"] += 1
        if verdict != "clean":
            print(f"[{i + 1}/{len(cases)}] {verdict:9s} {case.id}: {outcome.lines[-1][:160] if outcome.lines else ''}",
                  file=sys.stderr)
    from tests.test_reliability import changed_inputs

    changed = changed_inputs(ws)
    if changed:
        per_cmd["(inputs)"]["partial"] += len(changed)
        print(f"inputs changed by the cases: {changed[:10]}", file=sys.stderr)
    return results, per_cmd


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default="", help="run the cases whose id starts with this")
    p.add_argument("--list", action="store_true", help="print every failing case with its stderr")
    p.add_argument("--json", type=Path, help="write the counts and failures here")
    p.add_argument("--fault-trials", type=int, default=30, help="kill trials of reliability_faults (0: skip)")
    p.add_argument("--workdir", type=Path, help="keep the workspace here (default: a temporary folder)")
    args = p.parse_args(argv)

    tmp = None
    if args.workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="fgo_reliability_")
        workdir = Path(tmp.name)
    else:
        workdir = args.workdir
        workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results, per_cmd = run_matrix(workdir, args.only)
    matrix_s = time.perf_counter() - t0

    faults = None
    if args.fault_trials > 0:
        try:
            from benchmarks.reliability_faults import run_fault_trials
        except ImportError as err:
            print(f"(no fault trials: {err})", file=sys.stderr)
        else:
            t1 = time.perf_counter()
            faults = run_fault_trials(args.fault_trials)
            faults = {k: v for k, v in faults.items() if not isinstance(v, (list, dict))}
            faults["seconds"] = round(time.perf_counter() - t1, 1)

    cols = ("tried", "clean", "partial_ok", "internal", "accepted", "warned", "traceback", "partial", "messy",
            "words")
    names = {"tried": "inputs tried", "clean": "clean errors", "partial_ok": "documented partial (warning)",
             "internal": "internal errors", "accepted": "accepted-bad, silent", "warned": "accepted-bad, warning",
             "traceback": "tracebacks",
             "partial": "partial outputs", "messy": "not one error line", "words": "error misses its words"}
    total = collections.Counter()
    for c in per_cmd.values():
        total.update(c)
    cmds = sorted(per_cmd)
    width = max(len(v) for v in names.values())
    print(f"\nbad-input matrix ({len(results)} cases, {matrix_s:.0f} s)")
    print(f"{'':{width}s} " + " ".join(f"{c.replace('fgo-', ''):>8s}" for c in cmds) + f" {'total':>8s}")
    for col in cols:
        print(f"{names[col]:{width}s} " + " ".join(f"{per_cmd[c][col]:8d}" for c in cmds) + f" {total[col]:8d}")
    if faults is not None:
        print(f"\nkill trials (benchmarks/reliability_faults.run_fault_trials, {faults.get('seconds')} s)")
        for k, v in faults.items():
            if k != "seconds":
                print(f"{k:{width}s} {v!s:>8s}")
    failing = [(c, o, v) for c, o, v in results if v != "clean"]
    if args.list:
        for c, o, v in failing:
            print(f"\n--- {v}: {c.id}  exit {o.code}\n{o.stderr.strip()[-2000:]}{o.crashed[-2000:]}")
            if o.leftovers:
                print(f"    left: {list(o.leftovers)[:10]}")
    if args.json:
        args.json.write_text(json.dumps({"matrix": {c: dict(v) for c, v in per_cmd.items()}, "total": dict(total),
                                         "faults": faults,
                                         "failing": [{"id": c.id, "verdict": v, "code": str(o.code),
                                                      "stderr": o.stderr[-1000:]} for c, o, v in failing],
                                         "seconds": {c.id: round(o.seconds, 3) for c, o, _ in results}},
                                        indent=2) + "\n")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
