"""Many logs × many gates in one command (``fgo-compare LOG LOG ...``, ``--manifest``, globs).

A fleet run is :func:`evaluation.compare.compare_many` over every (log, gate) pair on one
:class:`plumbing.pool.Executor` (the local worker processes, or a Ray cluster:
:class:`plumbing.ray_pool.RayExecutor`), with the many-log failure rule: a run that raises
or loses its worker is reported and run once more while the others go on; one that fails
twice is listed (in its log's ``comparison.md``, in the fleet table, in ``fleet.json``) and the
command ends with exit code 1 after writing everything else.

The results do not depend on the executor: every job is the same module-level function
(:func:`evaluation.compare.run_gate`) on the same log, gate and settings, single-threaded, so
trajectories are bit-identical and the summaries equal except their timing fields
(:data:`TIMING_KEYS`, :func:`comparable_summary`).

Outputs, in ``--out``: per log ``<name>/`` with exactly what single-log ``fgo-compare`` writes
(``comparison.json``, ``comparison.md``, the two plots, ``<gate>/`` run outputs) plus
``<name>/comparison.rrd`` (its Rerun recording, every gate side by side); ``fleet.md`` (one
table, a row per log and a column per gate) and ``fleet.json`` (every summary, the failures,
the executor). The per-log outputs are written by the local worker processes too
(:func:`write_log_outputs` is a pool job, handed to the pool as soon as the log's last gate has
run: ``run_fleet(..., on_log_done=...)``), so plotting does not serialise a parallel run and
mostly happens while other logs still run.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import Future, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from evaluation.compare import (Comparison, GateRun, GateSpec, comparison_products, compare_many, format_cell,
                                write_comparison)
from fgo.config import FgoConfig
from gnss_io.types import GnssLog
from plumbing.pool import Executor, LocalExecutor

__all__ = ["TIMING_KEYS", "FleetLog", "FleetResult", "run_fleet", "comparable_summary", "fleet_table_md",
           "fleet_json", "fleet_products", "write_log_outputs", "LogOutputs", "RECORDING"]

logger = logging.getLogger(__name__)

#: Summary fields that measure time (they differ between any two runs, whoever ran them).
TIMING_KEYS = ("wall_s", "epochs_per_s", "realtime_factor", "timings_s")

#: The Rerun recording of each log, in its folder.
RECORDING = "comparison.rrd"


@dataclass(frozen=True)
class FleetLog:
    """One log of a fleet: ``name`` (its output folder, unique), ``path``, the gates to run
    on it (``specs``) and those that cannot run there (``skipped``: (name, reason))."""

    name: str
    path: Path
    specs: tuple[GateSpec, ...]
    skipped: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class FleetResult:
    """Every comparison of a fleet run, by log name (the order of the logs).

    ``failed``: (log name, gate label, reason) of the runs that failed twice; ``wall_s``: the
    runs' elapsed time (s; with :class:`LogOutputs` as ``on_log_done`` it includes the folders
    written meanwhile, and all of them with one worker); ``workers``: jobs at once; ``executor``:
    where they ran (``local`` or ``ray ADDRESS``).
    """

    logs: tuple[FleetLog, ...]
    comparisons: dict[str, Comparison]
    failed: tuple[tuple[str, str, str], ...]
    wall_s: float
    workers: int
    executor: str

    @property
    def n_jobs(self) -> int:
        return sum(len(f.specs) for f in self.logs)

    @property
    def gate_keys(self) -> tuple[str, ...]:
        """Gate labels in first-seen order over the logs."""
        keys: list[str] = []
        for f in self.logs:
            keys += [s.key for s in f.specs if s.key not in keys]
        return tuple(keys)


def comparable_summary(d: dict[str, Any]) -> dict[str, Any]:
    """A run's summary dict without :data:`TIMING_KEYS` (what two executors must agree on)."""
    return {k: v for k, v in d.items() if k not in TIMING_KEYS}


def run_fleet(fleet: Sequence[FleetLog], logs: dict[str, GnssLog], config: FgoConfig = FgoConfig(), *,
              executor: Executor | None = None, jobs: int = 2, settings: dict | None = None,
              executor_name: str = "local", on_done: Callable[[str, GateRun], None] | None = None,
              on_failed: Callable[[str, str, str], None] | None = None,
              on_log_done: Callable[[str, Comparison], None] | None = None) -> FleetResult:
    """Every gate of every log of ``fleet`` (``logs``: name -> the read log) through one executor.

    ``on_done(log name, run)`` / ``on_failed(log name, gate label, reason)`` are called as jobs
    finish, ``on_log_done(log name, comparison)`` when a log's last run has (in this process; its
    comparison's ``wall_s`` runs from the start to that run). Returns the :class:`FleetResult`.
    """
    plan = {f.name: (logs[f.name], list(f.specs), str(f.path)) for f in fleet}
    skipped = {f.name: f.skipped for f in fleet}
    t0 = time.perf_counter()
    comps = compare_many(plan, config, jobs=jobs, settings=settings, executor=executor, on_done=on_done,
                         retry_errors=True, on_failed=on_failed,
                         on_log_done=None if on_log_done is None else
                         lambda name, comp: on_log_done(name, _with_skipped(comp, skipped[name])))
    wall = time.perf_counter() - t0
    comps = {f.name: _with_skipped(comps[f.name], f.skipped) for f in fleet}
    failed = tuple((f.name, g, why) for f in fleet for g, why in comps[f.name].failed)
    workers = next(iter(comps.values())).jobs if comps else 1
    return FleetResult(tuple(fleet), comps, failed, wall, workers, executor_name)


def _with_skipped(comp: Comparison, skipped: Sequence[tuple[str, str]]) -> Comparison:
    from dataclasses import replace

    return replace(comp, skipped=tuple(skipped) + comp.skipped)


# --------------------------------------------------------------------------- outputs

def fleet_products(fleet: Sequence[FleetLog]) -> list[str]:
    """Files a fleet run writes in ``--out`` (relative paths)."""
    files = ["fleet.md", "fleet.json"]
    for f in fleet:
        files += [f"{f.name}/{p}" for p in comparison_products(s.key for s in f.specs)] + [f"{f.name}/{RECORDING}"]
    return files


def write_log_outputs(out_dir: Path, comp: Comparison, log: GnssLog) -> str:
    """One log's folder: :func:`evaluation.compare.write_comparison` and its Rerun recording
    (:data:`RECORDING`). A module-level function, so the worker pool can run it. Returns the folder."""
    from evaluation.compare_view import log_comparison

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_comparison(out_dir, comp, log)
    log_comparison(comp, log, save=out_dir / RECORDING)
    return str(out_dir)


class LogOutputs:
    """Each log's folder (:func:`write_log_outputs` into ``stage/<name>``), started as soon as
    the log's last run has finished (pass it as ``run_fleet(..., on_log_done=...)``): on the
    local worker processes of ``executor`` (in this process with one worker), so that plots and
    recordings are made while other logs still run; in this process for any other executor (a
    Ray cluster's nodes may not see this file system). :meth:`wait` returns when all are
    written (and raises what a writer raised). ``on_written(name, what)`` reports each log, in
    this process."""

    def __init__(self, executor: Executor, stage: Path, logs: dict[str, GnssLog], *,
                 on_written: Callable[[str, str], None] | None = None):
        self._ex = executor if isinstance(executor, LocalExecutor) else LocalExecutor(1)
        self._stage, self._logs, self._on_written = Path(stage), logs, on_written
        self._pending: dict[Future, tuple[str, tuple]] = {}

    def __call__(self, name: str, comp: Comparison) -> None:
        if not comp.runs:
            self._report(name, "no run finished: no outputs")
        else:
            item = (self._stage / name, comp, self._logs[name])
            self._pending[self._ex.submit(write_log_outputs, *item)] = (name, item)
        self.poll()

    def poll(self) -> None:
        """Report the folders written since the last call (e.g. as each run finishes)."""
        self._collect(block=False)

    def wait(self) -> None:
        """Block until every log's folder is written."""
        self._collect(block=True)

    def _collect(self, *, block: bool) -> None:
        futures = list(self._pending)
        ready = as_completed(futures) if block else [f for f in futures if f.done()]
        for fut in ready:
            name, item = self._pending.pop(fut)
            if isinstance(fut.exception(), BrokenProcessPool):  # its worker died: write here
                write_log_outputs(*item)
            else:
                fut.result()
            self._report(name, "outputs written")

    def _report(self, name: str, what: str) -> None:
        if self._on_written is not None:
            self._on_written(name, what)


def fleet_table_md(res: FleetResult) -> str:
    """One Markdown table: a row per log, a column per gate; each cell the run's horizontal
    RMSE (m; "div." when it diverged), or its excluded share on a log without reference,
    "failed" or "—" (gate not run on that log). Below: per gate the mean RMSE over the logs it
    ran on and how many of them diverged."""
    keys = res.gate_keys
    lines = ["| log | epochs | " + " | ".join(f"{k} h_rmse m" for k in keys) + " |",
             "|---|---:|" + "---:|" * len(keys)]
    rmse: dict[str, list[float]] = {k: [] for k in keys}
    div: dict[str, list[bool]] = {k: [] for k in keys}
    for f in res.logs:
        comp = res.comparisons[f.name]
        failed = dict(comp.failed)
        n_ep = comp.runs[0].result.n_epochs if comp.runs else None
        cells = []
        for k in keys:
            if k in failed:
                cells.append("failed")
                continue
            try:
                r = comp.run(k)
            except KeyError:
                cells.append("—")
                continue
            a = r.summary.accuracy
            if a is None:
                cells.append(f"excl. {100 * r.scores.excluded_fraction:.1f} %")
                continue
            rmse[k].append(float(a.final.h_rmse_m))
            div[k].append(bool(a.divergence.diverged))
            cells.append(format_cell(a.final.h_rmse_m) + (" div." if a.divergence.diverged else ""))
        lines.append(f"| {f.name} | {n_ep if n_ep is not None else '—'} | " + " | ".join(cells) + " |")
    lines.append("| **mean** | | " + " | ".join(format_cell(sum(v) / len(v)) if v else "—" for v in rmse.values()) + " |")
    lines.append("| diverged | | " + " | ".join(f"{sum(v)}/{len(v)}" if v else "—" for v in div.values()) + " |")
    return "\n".join(lines) + "\n"


def fleet_md(res: FleetResult) -> str:
    """``fleet.md``: the fleet table with a heading and what it counts."""
    n_fail = len(res.failed)
    head = [f"# fgo-compare: {len(res.logs)} logs × {len(res.gate_keys)} gates", "",
            f"{res.n_jobs} runs in {res.wall_s:.1f} s on {res.workers} worker{'s' if res.workers > 1 else ''} "
            f"({res.executor}); {n_fail} failed.", ""]
    notes = ["", "- Horizontal RMSE of each final trajectory against its log's reference; div.: above 30 m for "
                 "more than 3 s. Each log's own table, plots and Rerun recording are in its folder."]
    if res.failed:
        notes.append("- Failed twice: " + "; ".join(f"{n}: {g}: {why}" for n, g, why in res.failed) + ".")
    return "\n".join(head) + fleet_table_md(res) + "\n".join(notes) + "\n"


def fleet_json(res: FleetResult) -> dict[str, Any]:
    """``fleet.json``: per log its path, the gate summaries (as ``comparison.json``), the
    skipped and the failed gates; and the run's executor, workers, job counts and wall time."""
    logs = {}
    for f in res.logs:
        comp = res.comparisons[f.name]
        logs[f.name] = {"path": str(f.path), "gates": comp.summaries(), "skipped": dict(comp.skipped),
                        "failed": dict(comp.failed)}
    return {"executor": res.executor, "workers": res.workers, "jobs": res.n_jobs, "failed_jobs": len(res.failed),
            "wall_s": res.wall_s, "gates": list(res.gate_keys), "logs": logs}
