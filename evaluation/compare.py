"""Several observation gates on the same log, side by side (what ``fgo-compare`` does).

:func:`compare_gates` runs :func:`fgo.run.run_fgo` once per gate (in worker processes when
``jobs > 1``: each run is independent and single-threaded, so two gates on two cores take
the time of one) and scores every run the same way:

- the ``fgo-run`` summary (:func:`fgo.summary.summarize`, a :class:`~fgo.summary.RunSummary`:
  h_rmse_m, h_p95_m, h_max_m, diverged, ...);
- ``t_first_divergence_s``: seconds from the log's first epoch to the start of the first
  excursion that makes the run diverge (the toolkit's definition, :mod:`gnss_io.metrics`: horizontal
  error above 30 m for longer than 3 s), None when it never diverges;
- ``excluded_fraction``: share of the candidate observations the gate excluded;
- where the log has NLOS labels, ``exclusion_precision`` / ``exclusion_recall``: the
  exclusions scored as NLOS predictions against the labels (:func:`gnss_io.metrics.
  classification_metrics`, labelled observations only); these are :class:`GateScores`.

:func:`resolve_gates` turns gate names into :class:`GateSpec` s and decides what happens to
gates that cannot run here (a learned gate without its model file, the oracle on a log
without labels): named explicitly by the user they are an error naming all of them; taken
from the default list they are skipped with a warning (and listed in ``comparison.md``).

The runs go through a :class:`plumbing.pool.Executor` (local worker processes by default, at
most :data:`plumbing.pool.MAX_WORKERS`); the log is pickled to them with each job and the
:class:`~fgo.run.RunResult` comes back. A worker that dies (a crash in native code) costs
only its own job: it is retried once alone, and a gate whose run kills that process too is
listed as skipped with the reason.
"""

from __future__ import annotations

import logging
import math
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray

from epochs.labels import align_labels
from fgo.run import RunResult, run_fgo
from fgo.config import FgoConfig
from fgo.summary import OUTPUT_FILES, RunSummary, run_errors_m, summarize, write_outputs
from gate.base import available_gates, is_known_gate, make_gate
from plumbing.errors import FgoError, InputError
from plumbing.pool import MAX_WORKERS, Executor, JobFailure, n_workers, parallel_map
from plumbing.products import write_json
from gnss_io.metrics import DIVERGENCE_MIN_DURATION_S, DIVERGENCE_THRESHOLD_M, classification_metrics
from gnss_io.types import GnssLog

__all__ = [
    "DEFAULT_GATES",
    "MIN_PARALLEL_EPOCHS",
    "GateSpec",
    "GateScores",
    "GateRun",
    "Comparison",
    "parse_gate_list",
    "resolve_gates",
    "check_gate_names",
    "CheckedGates",
    "check_gates",
    "run_gate",
    "compare_gates",
    "compare_many",
    "exclusion_scores",
    "comparison_table_md",
    "comparison_products",
    "write_comparison",
    "entity_name",
]

logger = logging.getLogger(__name__)

#: Gates ``fgo-compare`` runs without ``--gates`` (the paper's models and the two baselines).
DEFAULT_GATES = ("passthrough", "raim", "svm", "xgboost", "lstm", "attn_lstm")


@dataclass(frozen=True)
class GateSpec:
    """One gate to run: registry ``name``, its keyword ``params`` and a display ``label``.

    The label names the run in tables, plots and the Rerun recording (default: the name);
    two specs of the same gate with different parameters need different labels.
    """

    name: str
    params: tuple[tuple[str, object], ...] = ()
    label: str = ""

    @property
    def key(self) -> str:
        return self.label or self.name

    def build(self):
        """The gate object (:func:`gate.base.make_gate`); FgoError if it cannot be built."""
        return make_gate(self.name, **dict(self.params))


@dataclass(frozen=True)
class GateScores:
    """What ``fgo-compare`` adds to a run's summary (``comparison.json``, per gate).

    ``label``: the run's label; ``gate_params``: the gate's parameters as text;
    ``t_first_divergence_s``: s from the first epoch to the start of the first excursion that
    makes the run diverge (None if it never does or without reference); ``excluded_fraction``:
    share of the candidate observations the gate excluded; ``exclusion_precision`` /
    ``exclusion_recall``: the exclusions as NLOS detections against the labels, over
    ``n_labelled`` labelled observations (None, None, 0 without labels).
    """

    label: str
    gate_params: dict[str, str]
    t_first_divergence_s: float | None
    excluded_fraction: float
    exclusion_precision: float | None
    exclusion_recall: float | None
    n_labelled: int


@dataclass(frozen=True)
class GateRun:
    """One gate's run and its scores.

    ``summary``: the ``fgo-run`` summary; ``scores``: what the comparison adds.
    ``h_err_m`` (E,): horizontal error of the final trajectory per epoch (NaN without
    reference). ``nlos_label`` (M,): label of every candidate observation of ``result``
    (−1 unknown; all −1 without labels).
    """

    spec: GateSpec
    result: RunResult
    summary: RunSummary
    scores: GateScores
    h_err_m: NDArray[np.float64]
    nlos_label: NDArray[np.int8]

    @property
    def key(self) -> str:
        return self.spec.key

    def to_dict(self) -> dict[str, Any]:
        """The run's ``summary.json`` / ``comparison.json`` entry: the summary, then the scores."""
        return {**self.summary.to_dict(), **asdict(self.scores)}


@dataclass(frozen=True)
class Comparison:
    """All runs of one :func:`compare_gates` call, in the order of the specs."""

    log_path: str
    runs: tuple[GateRun, ...]
    skipped: tuple[tuple[str, str], ...] = ()
    wall_s: float = 0.0
    jobs: int = 1
    settings: dict = field(default_factory=dict)
    #: (gate label, reason) of runs that failed twice (``compare_many(..., retry_errors=True)``)
    failed: tuple[tuple[str, str], ...] = ()

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(r.key for r in self.runs)

    def run(self, key: str) -> GateRun:
        for r in self.runs:
            if r.key == key:
                return r
        raise KeyError(key)

    def summaries(self) -> dict[str, dict[str, Any]]:
        """``comparison.json`` content: gate label -> :meth:`GateRun.to_dict`."""
        return {r.key: r.to_dict() for r in self.runs}


# --------------------------------------------------------------------------- gate lists

def parse_gate_list(text: str) -> tuple[str, ...]:
    """``"passthrough, raim"`` -> ``("passthrough", "raim")``; InputError for an empty list or repeats."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise InputError(f"--gates: no gate names in {text!r}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"--gates: {', '.join(dup)} given twice")
    return names


def resolve_gates(names: Sequence[str], *, explicit: bool, params: dict[str, dict[str, object]] | None = None,
                  log: GnssLog | None = None, warn: bool = True) -> tuple[list[GateSpec], list[tuple[str, str]]]:
    """Check that every gate in ``names`` exists and can run; returns (specs, skipped).

    Parameters
    ----------
    names : registry names.
    explicit : the user named these gates (``--gates``): any that cannot run is an error.
        Otherwise (the default list) those are skipped and returned as ``(name, reason)``.
    params : per gate name, keyword parameters (e.g. ``{"attn_lstm": {"model": path}}``).
    log : when given, gates that need labels are unavailable on a log without them.
    warn : log a warning for each skipped gate (:func:`warn_skipped`).

    Raises
    ------
    InputError
        for unknown names (listing the known gates), for gates named in ``params`` but not
        in ``names``, and (``explicit``) for gates that cannot be built here.
    """
    specs, bad, _needs = _resolve(names, explicit, params, log, warn)
    return specs, bad


def _resolve(names: Sequence[str], explicit: bool, params: dict[str, dict[str, object]] | None,
             log: GnssLog | None, warn: bool) -> tuple[list[GateSpec], list[tuple[str, str]], dict[str, bool]]:
    """:func:`resolve_gates`, and per spec key whether its gate needs labels (from the one build)."""
    params = dict(params or {})
    check_gate_names(names, params)
    has_labels = log is not None and log.labels is not None and len(log.labels) > 0
    specs: list[GateSpec] = []
    bad: list[tuple[str, str]] = []
    needs: dict[str, bool] = {}
    taken = set(names)
    for n in names:
        spec = GateSpec(n, tuple(sorted(params.get(n, {}).items())))
        try:
            gate = spec.build()
        except FgoError as err:
            bad.append((n, str(err)))
            continue
        own = getattr(gate, "name", n)
        if isinstance(own, str) and own != n and own not in taken:  # a plugin's own name labels its run
            spec = replace(spec, label=own)
            taken.add(own)
        needs_labels = bool(getattr(gate, "needs_labels", False))
        if log is not None and needs_labels and not has_labels:
            bad.append((n, "needs NLOS labels (/labels/nlos) and the log has none"))
            continue
        specs.append(spec)
        needs[spec.key] = needs_labels
    if bad and explicit:
        raise InputError("gate" + ("s " if len(bad) > 1 else " ") + ", ".join(n for n, _ in bad)
                         + " cannot run: " + "; ".join(f"{n}: {why}" for n, why in bad))
    if warn:
        warn_skipped(bad)
    return specs, bad, needs


def warn_skipped(skipped: Sequence[tuple[str, str]]) -> None:
    """One warning per gate of the default list that cannot run here: ``(name, reason)``."""
    for n, why in skipped:
        logger.warning("skipping gate %s: %s", n, why)


def check_gate_names(names: Sequence[str], params: dict[str, dict[str, object]] | None = None) -> None:
    """The cheap part of :func:`resolve_gates` (no gate is built, no model read): InputError for
    unknown names (listing the known gates) and for parameters of gates not in ``names``."""
    # module:Class texts count as known (building them says what is wrong); the learned gates'
    # module is only imported when a name needs it
    unknown = [n for n in names if not is_known_gate(n)]
    known = available_gates() if unknown else ()
    if unknown:
        raise InputError(f"unknown gate{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))}; "
                         f"known gates: {', '.join(known)}")
    stray = sorted(set(params or {}) - set(names))
    if stray:
        raise InputError(f"parameters given for {', '.join(stray)}, which {'is' if len(stray) == 1 else 'are'} "
                         f"not among the gates to run ({', '.join(names)})")


@dataclass(frozen=True)
class CheckedGates:
    """What :func:`check_gates` found: the gates that can run (``specs``), those of the default
    list that cannot (``skipped``: (name, reason)), and per spec key whether the gate needs the
    log's NLOS labels (``needs_labels``, e.g. the oracle)."""

    specs: tuple[GateSpec, ...]
    skipped: tuple[tuple[str, str], ...]
    needs_labels: dict[str, bool]


def check_gates(names: Sequence[str], explicit: bool, params: dict[str, dict[str, object]] | None = None,
                warn: bool = True) -> CheckedGates:
    """:func:`resolve_gates` (every gate built once, its model read) and which gates need labels.
    Module level with positional arguments: a worker process can run it (``fgo-compare`` of many
    logs does, so that its own process never loads the gates' libraries)."""
    specs, skipped, needs = _resolve(names, explicit, params, None, warn)
    return CheckedGates(tuple(specs), tuple(skipped), needs)


# --------------------------------------------------------------------------- scores

def exclusion_scores(keep: NDArray, nlos_label: NDArray) -> tuple[float | None, float | None, int]:
    """Precision and recall of the exclusions (``~keep``) as NLOS detections, and the number
    of labelled observations they are scored on; (None, None, 0) without labels, precision
    None when no labelled observation was excluded."""
    lab = np.asarray(nlos_label)
    n_lab = int(np.sum(lab >= 0))
    if n_lab == 0:
        return None, None, 0
    excluded = ~np.asarray(keep, dtype=bool)
    m = classification_metrics(lab, excluded.astype(np.float64), threshold=0.5)
    # precision of no exclusions at all is undefined (not 0: nothing was wrongly excluded)
    prec = float(m["nlos_precision"]) if np.any(excluded & (lab >= 0)) else None
    return prec, float(m["nlos_recall"]), n_lab


def _score(spec: GateSpec, result: RunResult, log: GnssLog, log_path: str, settings: dict | None) -> GateRun:
    summary = summarize(result, log, log_path=log_path, settings=settings)
    h_err, _ = run_errors_m(result, log)
    if log.labels is not None and len(log.labels) > 0:
        nlos_rows, _err = align_labels(log.obs.t_gps_s, log.obs.sat_id, log.obs.signal, log.labels)
        nlos = nlos_rows[result.obs_row]
    else:
        nlos = np.full(result.obs_row.shape, -1, dtype=np.int8)
    prec, rec, n_lab = exclusion_scores(result.keep, nlos)
    n_obs = int(result.keep.size)
    # summarize's divergence is of the same errors (its first_s is None when none are finite)
    first = summary.accuracy.divergence.first_s if summary.accuracy is not None else None
    scores = GateScores(
        label=spec.key, gate_params={k: str(v) for k, v in spec.params}, t_first_divergence_s=first,
        excluded_fraction=(n_obs - int(result.keep.sum())) / n_obs if n_obs else float("nan"),
        exclusion_precision=prec, exclusion_recall=rec, n_labelled=n_lab)
    return GateRun(spec, result, summary, scores, h_err, nlos)


# --------------------------------------------------------------------------- running

def run_gate(log: GnssLog, spec: GateSpec, config: FgoConfig = FgoConfig(), *, log_path: str = "",
             settings: dict | None = None) -> GateRun:
    """One gate on ``log``: :func:`fgo.run.run_fgo`, then the scores (module docstring)."""
    gate = spec.build()
    result = run_fgo(log, gate, config, path=log_path or "log")
    return _score(spec, result, log, log_path, settings)


def _check_specs(specs: Sequence[GateSpec]) -> None:
    if not specs:
        raise InputError("no gates to compare")
    keys = [s.key for s in specs]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise InputError(f"gate labels must be unique, {', '.join(dup)} given twice")


#: Below this many epochs × gates a comparison without a given executor runs in this process:
#: starting a worker (importing GTSAM and torch) takes 2–3 s, about what 1000 epochs of a
#: rule gate cost, so small comparisons would only get slower.
MIN_PARALLEL_EPOCHS = 2000


def compare_gates(log: GnssLog, specs: Sequence[GateSpec], config: FgoConfig = FgoConfig(), *,
                  jobs: int = MAX_WORKERS, log_path: str = "", settings: dict | None = None,
                  skipped: Sequence[tuple[str, str]] = (), executor: Executor | None = None,
                  min_parallel_epochs: int = MIN_PARALLEL_EPOCHS,
                  on_done: Callable[[GateRun], None] | None = None) -> Comparison:
    """Run every gate of ``specs`` on ``log`` (in parallel processes when ``jobs > 1`` and the
    work is large enough, see :data:`MIN_PARALLEL_EPOCHS`).

    Raises InputError when ``specs`` is empty or two specs share a label.
    """
    comps = compare_many({"log": (log, list(specs), log_path)}, config, jobs=jobs, settings=settings,
                         executor=executor, min_parallel_epochs=min_parallel_epochs,
                         on_done=None if on_done is None else (lambda _name, run: on_done(run)))
    return replace(comps["log"], skipped=tuple(skipped) + comps["log"].skipped)


def compare_many(plan: dict[str, tuple[GnssLog, Sequence[GateSpec], str]], config: FgoConfig = FgoConfig(), *,
                 jobs: int = MAX_WORKERS, settings: dict | None = None, executor: Executor | None = None,
                 min_parallel_epochs: int = MIN_PARALLEL_EPOCHS,
                 on_done: Callable[[str, GateRun], None] | None = None, retry_errors: bool = False,
                 on_failed: Callable[[str, str, str], None] | None = None,
                 on_log_done: Callable[[str, Comparison], None] | None = None) -> dict[str, Comparison]:
    """Several comparisons at once: ``plan`` maps a name to (log, specs, log path).

    All (log, gate) runs share the workers, so a short log does not leave one idle. Without
    an ``executor``, fewer than ``min_parallel_epochs`` epochs × gates run in this process.
    Returns name -> :class:`Comparison` (``wall_s``: elapsed time of the whole call).

    ``retry_errors`` (many-log ``fgo-compare``): a run that raises is retried once
    (:mod:`plumbing.pool`); one that fails twice is listed in its comparison's ``failed``,
    ``on_failed(name, gate label, reason)`` is called, and a log whose every run failed gets
    a comparison without runs instead of an error. Without it a raising run stops the call.

    ``on_log_done(name, comparison)`` is called (in this process) as soon as every run of a log
    has finished, with the comparison returned for it; its ``wall_s`` is then the time from the
    call's start to that log's last run (e.g. to write a log's outputs while others still run).
    """
    for _log, specs, _p in plan.values():
        _check_specs(list(specs))
    work = sum(log.obs.n_epochs * len(specs) for log, specs, _p in plan.values())
    if executor is None and work < min_parallel_epochs:
        jobs = 1
    t0 = time.perf_counter()
    items, where = [], []
    for name, (log, specs, path) in plan.items():
        for s in specs:
            items.append((log, s, config, path, settings))
            where.append(name)
    n_jobs = executor.workers if executor is not None else n_workers(jobs, len(items))
    results: dict[int, Any] = {}
    left = {name: len(specs) for name, (_log, specs, _p) in plan.items()}
    out: dict[str, Comparison] = {}

    def comparison(name: str, wall: float) -> Comparison:
        mine = [(items[i][1], results[i]) for i in range(len(items)) if where[i] == name]
        lost = tuple((s.key, r.reason) for s, r in mine if isinstance(r, JobFailure))
        return Comparison(plan[name][2], tuple(r for _s, r in mine if isinstance(r, GateRun)),
                          () if retry_errors else lost, wall, n_jobs, dict(settings or {}),
                          failed=lost if retry_errors else ())

    def finished(i: int, r: Any) -> None:
        results[i] = r
        if isinstance(r, GateRun):
            if on_done is not None:
                on_done(where[i], r)
        elif on_failed is not None:
            on_failed(where[i], items[i][1].key, r.reason)
        left[where[i]] -= 1
        if on_log_done is not None and left[where[i]] == 0:
            out[where[i]] = comparison(where[i], time.perf_counter() - t0)
            on_log_done(where[i], out[where[i]])

    labels = [f"{items[i][3] or where[i]}: {items[i][1].key}" for i in range(len(items))] if retry_errors else None
    runs = parallel_map(_run_gate_item, items, jobs=jobs, executor=executor, on_done=finished,
                        retry_errors=retry_errors, labels=labels)
    wall = time.perf_counter() - t0
    results = dict(enumerate(runs))
    for name in plan:
        if name not in out:
            out[name] = comparison(name, wall)
        if not out[name].runs and not retry_errors:
            raise FgoError(f"{plan[name][2] or name}: every gate run failed ({out[name].skipped[0][1]})")
    return {name: out[name] for name in plan}


def _run_gate_item(log: GnssLog, spec: GateSpec, config: FgoConfig, log_path: str, settings: dict | None) -> GateRun:
    return run_gate(log, spec, config, log_path=log_path, settings=settings)


# --------------------------------------------------------------------------- outputs

def entity_name(label: str) -> str:
    """A label as one Rerun entity-path part / file name: letters, digits, ``_``, ``-``, ``.``."""
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", label).strip("_")
    return s or "gate"


def format_cell(v: Any, digits: int = 2, *, pct: bool = False) -> str:
    """A table cell: "—" for None or a non-finite number, yes/no for a bool, else ``digits``
    decimals (``pct``: a share in per cent)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if pct:
        return f"{100.0 * float(v):.1f}"
    return f"{float(v):.{digits}f}"


def comparison_table_md(comp: Comparison) -> str:
    """The comparison as one Markdown table (columns depend on reference and labels)."""
    runs = comp.runs
    has_truth = any(r.summary.accuracy is not None for r in runs)
    has_labels = any(r.scores.n_labelled for r in runs)
    head = ["gate"]
    if has_truth:
        head += ["h_rmse m", "h_p95 m", "h_max m", "diverged", "first divergence s"]
    head += ["excluded %"]
    if has_labels:
        head += ["excl. precision", "excl. recall"]
    head += ["wall s"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in runs:
        a, sc = r.summary.accuracy, r.scores
        row = [r.key]
        if has_truth:
            row += ([format_cell(a.final.h_rmse_m), format_cell(a.final.h_p95_m), format_cell(a.final.h_max_m),
                     format_cell(a.divergence.diverged), format_cell(sc.t_first_divergence_s, 1)] if a is not None else ["—"] * 5)
        row += [format_cell(sc.excluded_fraction, pct=True)]
        if has_labels:
            row += [format_cell(sc.exclusion_precision), format_cell(sc.exclusion_recall)]
        row += [format_cell(r.summary.wall_s, 1)]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def _comparison_md(comp: Comparison, log: GnssLog) -> str:
    first = comp.runs[0]
    n_ep = first.result.n_epochs
    lines = [f"# fgo-compare: {Path(comp.log_path).name or 'log'}", "",
             f"{n_ep} epochs over {first.result.duration_s:.0f} s; {len(comp.runs)} gates in {comp.wall_s:.1f} s "
             f"({comp.jobs} worker process{'es' if comp.jobs > 1 else ''}).", ""]
    lines.append(comparison_table_md(comp))
    notes = []
    if any(r.summary.accuracy is not None for r in comp.runs):
        notes.append(f"Horizontal error of the final trajectory against the log's reference; diverged: above "
                     f"{DIVERGENCE_THRESHOLD_M:g} m for more than {DIVERGENCE_MIN_DURATION_S:g} s; first divergence: "
                     "seconds from the first epoch to the start of that excursion.")
    else:
        notes.append("The log has no reference trajectory: no accuracy or divergence figures.")
    if any(r.scores.n_labelled for r in comp.runs):
        notes.append(f"Exclusions scored as NLOS detections against the log's labels "
                     f"({first.scores.n_labelled} labelled candidate observations).")
    if comp.skipped:
        notes.append("Skipped (not available here): " + "; ".join(f"{n}: {why}" for n, why in comp.skipped) + ".")
    if comp.failed:
        notes.append("Failed (twice, so not in the table): " + "; ".join(f"{n}: {why}" for n, why in comp.failed) + ".")
    lines += [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def comparison_products(keys: Iterable[str]) -> list[str]:
    """Files :func:`write_comparison` writes (relative to the output folder)."""
    files = ["comparison.json", "comparison.md", "error_over_time.png", "error_cdf.png"]
    for k in keys:
        files += [f"{entity_name(k)}/{f}" for f in OUTPUT_FILES]
    return files


def write_comparison(out_dir: Path, comp: Comparison, log: GnssLog) -> list[Path]:
    """``comparison.json``, ``comparison.md``, the two plots and per gate the ``fgo-run``
    outputs (``<gate>/trajectory.csv``, ``excluded.csv``, ``summary.json``) in ``out_dir``
    (which must exist). Returns the written paths."""
    from evaluation.plots import plot_error_cdf, plot_error_over_time

    out_dir = Path(out_dir)
    written = []
    write_json(out_dir / "comparison.json", comp.summaries())
    (out_dir / "comparison.md").write_text(_comparison_md(comp, log))
    written += [out_dir / "comparison.json", out_dir / "comparison.md"]
    series = [(r.key, r.result.t_gps_s - r.result.t_gps_s[0], r.h_err_m) for r in comp.runs]
    title = Path(comp.log_path).name or "log"
    written.append(plot_error_over_time(series, out_dir / "error_over_time.png", title=title))
    written.append(plot_error_cdf(series, out_dir / "error_cdf.png", title=title))
    for r in comp.runs:
        d = out_dir / entity_name(r.key)
        d.mkdir(exist_ok=True)
        write_outputs(d, r.result, log, r.to_dict())
        written += [d / f for f in OUTPUT_FILES]
    return written

