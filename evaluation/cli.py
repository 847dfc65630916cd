"""``fgo-compare`` and ``fgo-report``: parse arguments, call :mod:`evaluation.compare` / :mod:`evaluation.report`.

Console scripts (pyproject): ``fgo-compare = "evaluation.cli:compare_main"``,
``fgo-report = "evaluation.cli:report_main"``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from argparse import Namespace
from pathlib import Path

from plumbing.cli_support import cli_main, parse_value
from gate.params import check_gate_params
from plumbing.cli_types import FgoArgumentParser, int_in
from plumbing.errors import InputError

__all__ = ["compare_main", "report_main", "build_compare_parser", "build_report_parser", "compare_config"]

logger = logging.getLogger(__name__)

_COMPARE_EXAMPLES = """examples:
  fgo-sim --preset deep_urban --duration 300 --rate 1 --systems GE --seed 501 -o deep.mcap
  fgo-compare deep.mcap --out cmp_deep --save cmp_deep/comparison.rrd
  fgo-compare deep.mcap --gates passthrough,raim,oracle --out cmp_rules --jobs 1
  fgo-compare deep.mcap --gates passthrough,attn_lstm --model attn_lstm=my_attn.npz --out cmp_mine
  fgo-compare berlin_labels.mcap --gates passthrough,raim,oracle --gate-arg raim:p_false_alarm=1e-4 --out cmp_b
  fgo-compare deep.mcap --gates passthrough,examples.custom_gate:MyGate --out cmp_plugin   # from the repo root

  # many logs at once (paths, quoted globs, or --manifest FILE: one path or pattern per line, # comments)
  fgo-compare 'drives/*.mcap' --gates passthrough,raim,xgboost,attn_lstm --out cmp_fleet
  fgo-compare --manifest drives.txt --gates passthrough,raim --out cmp_fleet --ray auto   # on a Ray cluster

gates: without --gates the default list (passthrough,raim,svm,xgboost,lstm,attn_lstm) runs, and
default gates that cannot run here (a learned gate without its model file) are skipped with a
warning; gates named with --gates must all run, otherwise nothing runs and the error names them.

outputs (in --out):
  comparison.json   gate -> the fgo-run summary (h_rmse_m, h_p95_m, h_max_m, diverged, ...) plus
                    t_first_divergence_s, excluded_fraction, exclusion_precision/recall (labelled logs)
  comparison.md     the same as one table
  error_over_time.png, error_cdf.png   horizontal error per gate over time, and its CDF
  <gate>/           the fgo-run outputs of each gate (trajectory.csv, excluded.csv, summary.json)
  --save FILE.rrd   one Rerun recording: map and ENU views with every trajectory and the reference,
                    the errors of all gates in one plot, a sky plot per gate (excluded satellites red)

many logs (more than one log, a glob pattern or --manifest; docs/fleets.md): every log x gate run is
one job on the local worker processes (--jobs) or on a Ray cluster (--ray ADDRESS|auto|local); the
results are the same whichever ran them. In --out: <log>/ per log with the outputs above and
<log>/comparison.rrd, plus fleet.md and fleet.json (a row per log, a column per gate). A run that
fails is reported and run once more while the others go on; one that fails twice is listed and the
command exits with 1 after writing the rest. Progress: jobs done / total (a bar on a terminal,
one line per job otherwise; --no-progress for neither).
"""

_REPORT_EXAMPLES = """examples:
  fgo-report --out report_full              # the paper's experiments: 4.6 min on an idle 2-core
                                            # machine (docs/report.md), 35 min at a load average of 7-17
  fgo-report --out /tmp/report_quick --quick   # small variant for CI: 1.7 min at a load average of 7
  # (report.md states its own wall time, per step, and the load average)
  fgo-report --out docs --force --work /tmp/fgo_report_work --keep-work

outputs (in --out): report.md (tables next to the paper's numbers), report.json (every number),
figures/report_*.png. --work holds the simulated logs, feature cache and trained models.
"""


def _add_smoother_options(p: argparse.ArgumentParser) -> None:
    # fgo-run's own definition (names, defaults, help), so fgo-compare builds the identical
    # FgoConfig (fgo.cli.smoother_config does the conversion for both).
    from fgo.cli import add_smoother_options

    add_smoother_options(p.add_argument_group("smoother (as fgo-run)"))


def build_compare_parser() -> argparse.ArgumentParser:
    p = FgoArgumentParser(
        prog="fgo-compare", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run several observation gates on the same log and compare the trajectories: accuracy, "
                    "divergence, exclusions (and their precision/recall against labels), side by side in "
                    "tables, plots and one Rerun recording.", epilog=_COMPARE_EXAMPLES)
    p.add_argument("log", nargs="*", metavar="LOG", help="fgo MCAP log(s) (fgo-convert / fgo-sim output): paths or quoted "
                   "glob patterns ('drives/*.mcap'); several logs (or a pattern, or --manifest) give the many-log "
                   "outputs described below")
    p.add_argument("--manifest", type=Path, action="append", default=[], metavar="FILE",
                   help="text file listing logs, one path or glob pattern per line (# comments; relative to the "
                        "file's folder); repeatable")
    p.add_argument("--gates", metavar="A,B,...", help="comma-separated gate names or plugins "
                   "(package.module:Class, importable from the current directory or PYTHONPATH; "
                   "default: passthrough,raim,svm,xgboost,lstm,attn_lstm)")
    p.add_argument("--model", action="append", default=[], metavar="GATE=PATH",
                   help="model file of a learned gate (repeatable)")
    p.add_argument("--gate-arg", action="append", default=[], metavar="GATE:KEY=VALUE",
                   help="gate parameter, e.g. raim:p_false_alarm=1e-4 (repeatable)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--save", type=Path, metavar="FILE.rrd", help="write the side-by-side Rerun recording here")
    p.add_argument("--mcap-out", type=Path, metavar="FILE.mcap",
                   help="also write the log with one topic /estimate/<gate label> per gate (foxglove.LocationFix, "
                        "WGS-84, for Foxglove's map beside /ground_truth; covariance type UNKNOWN: none exported yet)")
    p.add_argument("--jobs", type=int_in(1, 64), default=2, metavar="N",
                   help="worker processes (at most 2; 1 runs in this process, and so do comparisons of fewer "
                        "than 2000 epochs x gates, where starting workers costs more than it saves; "
                        "default %(default)s; not used with --ray)")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run the jobs on a Ray cluster instead: auto (the cluster this machine joined, e.g. by "
                        "'ray start --head'), HOST:PORT or ray://HOST:PORT of its head node, or local (a "
                        "2-CPU cluster started for this command); needs the ray package")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress output (default: a bar of jobs done / total on a terminal, else one line per job)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    _add_smoother_options(p)
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return p


def _gate_params(args: Namespace) -> dict[str, dict[str, object]]:
    params: dict[str, dict[str, object]] = {}
    for item in args.model:
        gate, sep, path = item.partition("=")
        if not sep or not gate.strip() or not path.strip():
            raise InputError(f"--model: expected GATE=PATH, got {item!r}")
        if not Path(path).is_file():
            raise InputError(f"{path}: model file not found (--model {gate}=...)")
        params.setdefault(gate.strip(), {})["model"] = Path(path)
    for item in args.gate_arg:
        # GATE may itself hold a colon (package.module:Class): the key follows the last one before "="
        head, eq, v = item.partition("=")
        gate, sep, k = head.rpartition(":")
        if not eq or not sep or not gate.strip() or not k.strip():
            raise InputError(f"--gate-arg: expected GATE:KEY=VALUE, got {item!r}")
        params.setdefault(gate.strip(), {})[k.strip()] = parse_value(v.strip())
    return {g: check_gate_params(g, kv) for g, kv in params.items()}


_SMOOTHER_DESTS = ("lag", "solver", "update_every", "key_interval", "robust", "robust_k", "weighting", "pr_sigma",
                   "elevation_mask_deg", "no_imu", "no_odometry", "no_doppler", "static")


def compare_config(args: Namespace):
    """(FgoConfig, settings dict) from the smoother options, exactly as ``fgo-run`` builds them.

    Starts from ``fgo-run``'s own defaults (its parser), so options fgo-compare does not
    expose keep fgo-run's defaults, then applies ours; :meth:`evaluation.run_cli.RunConfig.from_args`
    does the conversion.
    """
    from evaluation.run_cli import RunConfig, build_parser

    first = args.log[0] if isinstance(args.log, list) and args.log else (args.log or "log.mcap")
    ns = build_parser().parse_args([str(first), "--gate", "passthrough", "--no-viewer", "--no-progress"])
    for dest in _SMOOTHER_DESTS:
        if hasattr(args, dest) and hasattr(ns, dest):
            setattr(ns, dest, getattr(args, dest))
    rc = RunConfig.from_args(ns)
    settings = {k: v for k, v in rc.settings.items() if k != "gate_params"}
    return rc.fgo, settings


def _is_fleet(args: Namespace) -> bool:
    from plumbing.log_sets import is_pattern

    return len(args.log) > 1 or bool(args.manifest) or any(is_pattern(x) for x in args.log)


def _executor(args: Namespace, n_jobs: int, work_epochs: int):
    """The executor of this command: a Ray cluster (--ray), else local worker processes
    (one, in this process, for small work: :data:`evaluation.compare.MIN_PARALLEL_EPOCHS`)."""
    from evaluation.compare import MIN_PARALLEL_EPOCHS
    from plumbing.pool import LocalExecutor, n_workers

    if args.ray is not None:
        from plumbing.ray_pool import RayExecutor

        return RayExecutor(args.ray), f"ray {args.ray}"
    jobs = 1 if work_epochs < MIN_PARALLEL_EPOCHS else n_workers(args.jobs, n_jobs)
    return LocalExecutor(jobs), "local"


def _compare(args: Namespace) -> None:
    if args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    if not args.log and not args.manifest:
        raise InputError("no log given (LOG.mcap, a quoted glob pattern, or --manifest FILE)")
    if _is_fleet(args):
        _compare_fleet(args)
    else:
        _compare_one(args)


def _run_line(run) -> str:
    h_rmse = run.summary.h_rmse_m
    err = f"h_rmse {h_rmse:.2f} m" if h_rmse is not None else "no reference"
    return f"{run.key}: {err}, {100 * run.scores.excluded_fraction:.1f} % excluded ({run.summary.wall_s:.1f} s)"


def _compare_one(args: Namespace) -> None:
    from evaluation.compare import (DEFAULT_GATES, compare_gates, comparison_products, comparison_table_md,
                                    parse_gate_list, resolve_gates, write_comparison)
    from gnss_io.log import read_log
    from plumbing.pool import JobProgress
    from plumbing.products import OutputSet

    log_path = Path(args.log[0])
    if not log_path.is_file():
        raise InputError(f"{log_path}: no such log file")
    explicit = args.gates is not None
    names = parse_gate_list(args.gates) if explicit else DEFAULT_GATES
    params = _gate_params(args)
    config, settings = compare_config(args)
    outs = OutputSet(force=args.force)  # checked before the work, nothing created; one set at the end
    outs.folder(args.out, [])
    log = read_log(log_path)
    specs, skipped = resolve_gates(names, explicit=explicit, params=params, log=log)
    out = outs.folder(args.out, comparison_products(s.key for s in specs))
    if args.save is not None:
        outs.file(args.save, what="Rerun recording (--save)")
    if args.mcap_out is not None:
        outs.file(args.mcap_out, what="MCAP log with estimates (--mcap-out)")
    t0 = time.perf_counter()
    executor = None
    if args.ray is not None:
        from plumbing.ray_pool import RayExecutor

        executor = RayExecutor(args.ray)
    # a bar only on a terminal; in a pipe the lines fgo-compare always printed, one per gate
    bar = JobProgress("fgo-compare", len(specs), enabled=not args.no_progress and sys.stderr.isatty())

    def done(run) -> None:
        if bar.enabled:
            bar.done(_run_line(run))
        elif not args.no_progress:
            print(f"fgo-compare: {_run_line(run)}", file=sys.stderr)

    try:
        comp = compare_gates(log, specs, config, jobs=args.jobs, log_path=str(log_path), settings=settings,
                             skipped=skipped, on_done=done, executor=executor)
    finally:
        bar.close()
        if executor is not None:
            executor.close()
    with outs.writing():
        write_comparison(outs.staging(out), comp, log)
        if args.save is not None:
            from evaluation.compare_view import log_comparison

            log_comparison(comp, log, save=outs.path(args.save))
        if args.mcap_out is not None:
            from gnss_io.log import write_log_with_estimates

            write_log_with_estimates(outs.path(args.mcap_out), log,
                                     {r.key: (r.result.t_gps_s, r.result.p_ecef_m) for r in comp.runs})
    print(comparison_table_md(comp), end="")
    for n, why in skipped:
        print(f"skipped {n}: {why}")
    print(f"fgo-compare: wrote {out}/comparison.json, comparison.md, error_over_time.png, error_cdf.png"
          + (f" and {args.save}" if args.save is not None else "")
          + (f" and {args.mcap_out}" if args.mcap_out is not None else "") + f" ({time.perf_counter() - t0:.1f} s)",
          file=sys.stderr)


def _compare_fleet(args: Namespace) -> None:
    from evaluation.compare import DEFAULT_GATES, check_gate_names, check_gates, parse_gate_list, warn_skipped
    from evaluation.fleet import FleetLog, LogOutputs, fleet_json, fleet_md, fleet_products, fleet_table_md, run_fleet
    from gnss_io.log import read_log
    from plumbing.errors import FgoError
    from plumbing.log_sets import expand_logs, log_names
    from plumbing.pool import JobProgress, LocalExecutor
    from plumbing.products import OutputSet, write_json

    for opt, v in (("--save", args.save), ("--mcap-out", args.mcap_out)):
        if v is not None:
            raise InputError(f"{opt} names one file, but several logs are compared: each log's recording is "
                             f"OUT/<log>/comparison.rrd (run one log at a time for {opt})")
    paths = expand_logs(args.log, args.manifest)
    names = log_names(paths)
    explicit = args.gates is not None
    gates = parse_gate_list(args.gates) if explicit else DEFAULT_GATES
    params = _gate_params(args)
    args.log = [str(paths[0])]
    config, settings = compare_config(args)
    outs = OutputSet(force=args.force)
    outs.folder(args.out, [])  # checked before the work, nothing created
    t0 = time.perf_counter()
    from evaluation.compare import MIN_PARALLEL_EPOCHS

    executor, where = _executor(args, len(paths) * len(gates), MIN_PARALLEL_EPOCHS)
    if isinstance(executor, LocalExecutor):
        # The workers start (import GTSAM, the gates' libraries: xgboost alone takes ~2 s) while
        # this process checks the gates and reads the logs.
        heavy = ("gate.classical", "xgboost") if "xgboost" in gates else ("gate.classical",) if "svm" in gates else ()
        executor.prestart(("evaluation.compare", "gate.learned", "evaluation.fleet", "evaluation.compare_view",
                           "evaluation.plots", "matplotlib", "rerun", *heavy))
    try:
        check_gate_names(gates, params)  # a misspelt gate is one line at once
        # The gates are checked (built: their models read) once, not once per log. With local
        # workers a worker checks them while this process reads the logs: the worker loads the
        # gates' libraries for the runs anyway (xgboost ~2 s of CPU), and this process, which
        # reads the logs and writes the summary, then never does.
        pending = executor.submit(check_gates, gates, explicit, params, False) \
            if isinstance(executor, LocalExecutor) and executor.workers > 1 else None
        logs = {}
        for name, path in zip(names, paths):
            if pending is not None and pending.done():
                pending.result()  # a gate that cannot run stops the command now, not after the logs
            logs[name] = read_log(path)
        checked = pending.result() if pending is not None else check_gates(gates, explicit, params, False)
        warn_skipped(checked.skipped)
        specs, skipped, needs_labels = checked.specs, checked.skipped, checked.needs_labels
        fleet = []
        for name, path in zip(names, paths):
            has_labels = logs[name].labels is not None and len(logs[name].labels) > 0
            cannot = [s.key for s in specs if needs_labels[s.key] and not has_labels]
            if cannot and explicit:
                raise InputError(f"{path}: gate{'s' if len(cannot) > 1 else ''} {', '.join(cannot)} cannot run: "
                                 "needs NLOS labels (/labels/nlos) and the log has none")
            mine = tuple(s for s in specs if s.key not in cannot)
            if not mine:
                raise InputError(f"{path}: none of the gates can run on this log")
            fleet.append(FleetLog(name, path, mine, tuple(skipped) + tuple(
                (k, "needs NLOS labels (/labels/nlos) and the log has none") for k in cannot)))
        out = outs.folder(args.out, fleet_products(fleet))
    except BaseException:
        executor.close(cancel=True)
        raise
    n_jobs = sum(len(f.specs) for f in fleet)
    work = sum(logs[f.name].obs.n_epochs * len(f.specs) for f in fleet)
    if isinstance(executor, LocalExecutor) and executor.workers > 1 and work < MIN_PARALLEL_EPOCHS:
        executor.close(cancel=True)  # small work: in this process (the rule of single-log fgo-compare)
        executor = LocalExecutor(1)
    print(f"fgo-compare: {len(fleet)} logs x {len(gates)} gates = {n_jobs} runs on {executor.workers} "
          f"worker{'s' if executor.workers > 1 else ''} ({where})", file=sys.stderr)
    def run_done(name: str, text: str) -> None:
        bar.done(f"{name}: {text}")
        writer.poll()  # folders written meanwhile

    # the workers are stopped (leaving `with executor`) before an interrupted run's staged
    # outputs are removed (leaving `outs.writing()`), so that none writes into a removed folder
    try:
        with outs.writing():
            stage = outs.staging(out)
            with executor, JobProgress("fgo-compare", n_jobs + len(fleet), enabled=not args.no_progress) as bar:
                # each log's folder is written (on the workers) as soon as its last gate has run
                writer = LogOutputs(executor, stage, logs, on_written=lambda name, what: bar.done(f"{name}: {what}"))
                res = run_fleet(fleet, logs, config, executor=executor, settings=settings, executor_name=where,
                                on_done=lambda name, run: run_done(name, _run_line(run)),
                                on_failed=lambda name, g, why: run_done(name, f"{g}: FAILED twice ({why})"),
                                on_log_done=writer)
                writer.wait()
            write_json(stage / "fleet.json", fleet_json(res))
            (stage / "fleet.md").write_text(fleet_md(res))
    except BaseException:
        executor.close(cancel=True)  # e.g. the outputs could not be claimed
        raise
    print(fleet_table_md(res), end="")
    print(f"fgo-compare: wrote {out}/fleet.md, fleet.json and per log <log>/comparison.* ({len(fleet)} logs, "
          f"{n_jobs} runs, {time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    if res.failed:
        first = res.failed[0]
        raise FgoError(f"{len(res.failed)} of {n_jobs} runs failed twice (first: {first[0]}: {first[1]}: {first[2]}); "
                       f"the other results are written in {out}")


def build_report_parser() -> argparse.ArgumentParser:
    p = FgoArgumentParser(
        prog="fgo-report", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Reproduce the paper's experiments (Tables I-VII, Fig. 5-6, Sec. IV-E) on simulated "
                    "deep_urban (Hong-Kong-like) and urban (Aachen-like) drives and the real Berlin smartLoc "
                    "labels, as one Markdown report with figures, next to the paper's numbers.",
        epilog=_REPORT_EXAMPLES)
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--quick", action="store_true", help="small variant: short drives, few training epochs")
    p.add_argument("--work", type=Path, metavar="DIR",
                   help="folder for simulated logs, features and models (default: a temporary folder)")
    p.add_argument("--keep-work", action="store_true", help="keep the default temporary work folder")
    p.add_argument("--shared-data", type=Path, metavar="DIR",
                   help="real data folder (default $FGO_SHARED_DATA or ../shared/data next to the repository)")
    p.add_argument("--jobs", type=int_in(1, 2), default=2, metavar="N", help="worker processes (at most 2)")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return p


def _report(args: Namespace, argv: list[str] | None) -> None:
    from evaluation.experiments import ReportConfig
    from evaluation.report import REPORT_PRODUCTS, run_report

    if args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    from plumbing.products import OutputSet

    # The report is built in a staging folder inside --out and committed as one set at the end:
    # a failed or killed report leaves the previous one whole (plumbing.products).
    outs = OutputSet(force=args.force)
    out = outs.folder(args.out, REPORT_PRODUCTS, patterns=["figures/report_*.png"])
    cfg = ReportConfig.quick_config() if args.quick else ReportConfig.full_config()
    words = ["fgo-report"] + list(sys.argv[1:] if argv is None else argv)
    with outs.writing():
        run_report(cfg, outs.staging(out), work_dir=args.work, keep_work=args.keep_work,
                   shared_data=args.shared_data, jobs=args.jobs, command=" ".join(words),
                   progress=lambda msg: print(f"fgo-report: {msg}", file=sys.stderr))
    print(f"fgo-report: wrote {out / 'report.md'}", file=sys.stderr)


def compare_main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-compare``."""
    return cli_main("fgo-compare", build_compare_parser, _compare, argv)


def report_main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-report``."""
    return cli_main("fgo-report", build_report_parser, lambda args: _report(args, argv), argv)


if __name__ == "__main__":
    sys.exit(compare_main())
