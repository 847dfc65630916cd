"""``fgo-run``: parse arguments, build a config, run gate + smoother on a log, write and show results.

The command sits in ``evaluation`` because it shows its run in Rerun
(:mod:`evaluation.rerun_view`); the smoother's options and their conversion to an
:class:`~fgo.config.FgoConfig`, which ``fgo-compare`` shares, are :mod:`fgo.cli`'s.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from fgo.cli import add_smoother_options, smoother_config
from gate.params import check_gate_params
from plumbing.cli_support import cli_main, parse_value
from plumbing.cli_types import FgoArgumentParser
from plumbing.errors import InputError

__all__ = ["main", "build_parser", "RunConfig", "run_pipeline"]

logger = logging.getLogger(__name__)

_EXAMPLES = """examples:
  fgo-run --gate passthrough sim_open_sky.mcap --out out/open_sky --save out/open_sky.rrd
  fgo-run --gate raim berlin.mcap --out out/berlin_raim --no-viewer
  fgo-run --gate passthrough --robust cauchy berlin.mcap --out out/berlin_cauchy --no-viewer
  fgo-run --gate oracle deep_urban.mcap --out out/deep_oracle --solver batch --no-viewer
  fgo-run --gate attn_lstm --model my_models/attn_lstm.npz --weighting predicted deep.mcap --out out/deep_attn
  fgo-run --gate examples.custom_gate:MyGate deep.mcap --out out/deep_mine --no-viewer   # from the repository root

outputs (in --out):
  trajectory.csv  per epoch: time, antenna lat/lon/h and ECEF, body ECEF, velocity ENU, clocks,
                  satellites offered/kept, source (fgo, or spp before the smoother started), h_err_m
  excluded.csv    per observation the gate excluded: time, satellite, signal, el, az, C/N0,
                  post-fit residual, p_nlos and predicted sigma when the gate gives them
  summary.json    gate, epochs, wall_s (the run itself), command_s (process start to the summary),
                  epochs_per_s, realtime_factor, n_obs, n_excluded and,
                  with a reference in the log, h_rmse_m, h_p50_m, h_p95_m, h_max_m, diverged
                  (horizontal error > 30 m for more than 3 s; see docs/fgo.md)
"""


def process_age_s() -> float:
    """Seconds since this process started (Linux: /proc/self/stat; elsewhere since this module
    was imported): ``summary.json``'s ``command_s`` (start-up and imports included)."""
    try:
        import os

        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        start_s = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22: start time after boot
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        return max(uptime_s - start_s, 0.0)
    except (OSError, ValueError, IndexError):
        return time.perf_counter() - _IMPORTED_AT


_IMPORTED_AT = time.perf_counter()

#: the Rerun recording's name in the default output folder
DEFAULT_RECORDING = "recording.rrd"


def default_output_dir(log_path: Path, gate: str) -> Path:
    """``<log folder>/<log name>_<gate>/``: where ``fgo-run`` writes when given neither ``--out``
    nor ``--save`` (a plugin's ``module:Class`` becomes ``module_Class``)."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", gate).strip("_") or "gate"
    return Path(log_path).parent / f"{Path(log_path).stem}_{safe}"


@dataclass(frozen=True)
class RunConfig:
    """Everything ``fgo-run`` was asked to do (built once from the arguments)."""

    log_path: Path
    gate: str
    gate_params: tuple[tuple[str, object], ...] = ()
    out_dir: Path | None = None
    save_rrd: Path | None = None
    mcap_out: Path | None = None
    viewer: bool = True
    force: bool = False
    progress: bool = True
    fgo: object = None  # fgo.config.FgoConfig (imported lazily: keeps --help fast)
    settings: dict = field(default_factory=dict)

    @staticmethod
    def from_args(args: argparse.Namespace) -> "RunConfig":
        fgo, settings = smoother_config(args)
        params: list[tuple[str, object]] = []
        if args.model is not None:  # a path or a shipped model's name: the gate resolves it
            params.append(("model", args.model))
        for item in args.gate_arg:
            if "=" not in item:
                raise InputError(f"--gate-arg: expected KEY=VALUE, got {item!r}")
            k, v = item.split("=", 1)
            params.append((k.strip(), parse_value(v.strip())))
        params = list(check_gate_params(args.gate, dict(params)).items())
        settings["gate_params"] = {k: str(v) for k, v in params}
        out_dir, save_rrd = args.out, args.save
        if out_dir is None and save_rrd is None:
            # Nothing asked for: the results and a recording go beside the log, never lost to a
            # missing display (a viewer cannot open on a headless machine).
            out_dir = default_output_dir(args.log, args.gate)
            save_rrd = out_dir / DEFAULT_RECORDING
        return RunConfig(log_path=args.log, gate=args.gate, gate_params=tuple(params), out_dir=out_dir,
                         save_rrd=save_rrd, mcap_out=args.mcap_out, viewer=not args.no_viewer, force=args.force,
                         progress=not args.no_progress, fgo=fgo, settings=settings)


def build_parser() -> argparse.ArgumentParser:
    p = FgoArgumentParser(
        prog="fgo-run", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Tightly coupled GNSS(/INS) factor-graph smoother with a pluggable observation gate "
                    "(docs/fgo.md).", epilog=_EXAMPLES)
    p.add_argument("log", type=Path, help="fgo MCAP log (fgo-convert / fgo-sim output)")
    p.add_argument("--gate", required=True, metavar="NAME",
                   help="observation gate: passthrough, raim, oracle, a learned gate (attn_lstm, lstm, svm, xgboost), "
                        "an installed plugin (entry point group fgo.gates) or package.module:Class (imported from "
                        "the current directory or PYTHONPATH: code you choose to run; docs/python_api.md)")
    p.add_argument("--model", metavar="PATH", help="model file (or shipped model name) of a learned gate")
    p.add_argument("--gate-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="gate parameter, e.g. p_false_alarm=1e-4 for raim (repeatable)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="write trajectory.csv, excluded.csv, summary.json here (default, when neither --out nor "
                        "--save is given: LOGNAME_GATE/ beside the log, with the recording as recording.rrd)")
    p.add_argument("--save", type=Path, metavar="FILE.rrd", help="write the Rerun recording to this file")
    p.add_argument("--no-viewer", action="store_true", help="without --save: do not spawn a Rerun viewer")
    p.add_argument("--mcap-out", type=Path, metavar="FILE.mcap",
                   help="also write the log with the estimated trajectory as topic /estimate/<gate> "
                        "(foxglove.LocationFix, WGS-84, beside /ground_truth in Foxglove's map; the smoother's "
                        "rows carry their diagonal ENU covariance, DIAGONAL_KNOWN); does not replace the "
                        "default output folder")
    add_smoother_options(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return p


def run_pipeline(cfg: RunConfig) -> dict:
    """Read the log, run, write the outputs, log to Rerun; returns the summary dict."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.table import Table

    from fgo.run import check_log, run_fgo
    from fgo.summary import OUTPUT_FILES, run_errors_m, summarize, write_outputs
    from gate.base import make_gate
    from gnss_io.log import TOPICS, read_log
    from plumbing.products import OutputSet

    console = Console(stderr=True, soft_wrap=True)  # a line stays one line in a pipe or a log file
    # Outputs checked now (nothing created), claimed and written as one set at the end.
    outs = OutputSet(force=cfg.force)
    out = outs.folder(cfg.out_dir, OUTPUT_FILES) if cfg.out_dir is not None else None
    if cfg.save_rrd is not None:
        outs.file(cfg.save_rrd, what="Rerun recording (--save)")
    if cfg.mcap_out is not None:
        outs.file(cfg.mcap_out, what="MCAP log with estimates (--mcap-out)")
    gate = make_gate(cfg.gate, **dict(cfg.gate_params))
    t0 = time.perf_counter()
    # /labels/nlos only where it is read (a gate that needs labels; --mcap-out copies the whole
    # log): a labelled 10 Hz log decodes them in ~0.2 s of the command for nothing otherwise
    needs_labels = gate.needs_labels or cfg.mcap_out is not None
    log = read_log(cfg.log_path, topics=None if needs_labels else [k for k in TOPICS if k != "labels"])
    read_s = time.perf_counter() - t0
    check_log(log, gate, path=str(cfg.log_path))

    show = cfg.progress and sys.stderr.isatty()
    with Progress(TextColumn(f"fgo-run {gate.name}"), BarColumn(), TextColumn("{task.completed}/{task.total} epochs"),
                  TimeRemainingColumn(), console=console, transient=True, disable=not show) as bar:
        task = bar.add_task("run", total=log.obs.n_epochs)
        result = run_fgo(log, gate, cfg.fgo, path=str(cfg.log_path),
                         progress=lambda done, total: bar.update(task, completed=done))
    summary = summarize(result, log, log_path=str(cfg.log_path), settings=cfg.settings, read_s=read_s).to_dict()
    # The whole command so far beside the smoother's own wall_s: process start (interpreter,
    # imports, options, the gate and its model), reading the log, the run and its scoring;
    # not writing the files after this summary (docs/fgo.md, "Speed").
    summary["command_s"] = process_age_s()
    if out is not None or cfg.save_rrd is not None or cfg.mcap_out is not None:
        with outs.writing():
            if out is not None:
                write_outputs(outs.staging(out), result, log, summary)
            if cfg.mcap_out is not None:
                from gnss_io.log import write_log_with_estimates

                write_log_with_estimates(outs.path(cfg.mcap_out), log,
                                         {gate.name: (result.t_gps_s, result.p_ecef_m, result.p_sd_enu_m)})
            if cfg.save_rrd is not None:
                from evaluation.rerun_view import log_run

                err, _ = run_errors_m(result, log)
                log_run(result, log, err, save=outs.path(cfg.save_rrd), spawn=False)
    elif cfg.viewer:
        from evaluation.rerun_view import log_run

        err, _ = run_errors_m(result, log)
        log_run(result, log, err, save=None, spawn=True)

    tab = Table(title=f"fgo-run {cfg.log_path.name} --gate {gate.name}")
    tab.add_column("metric")
    tab.add_column("value", justify="right")
    hard = [k for k in ("epochs_predicted", "epochs_restart", "epochs_duplicate", "epochs_none", "clock_jumps")
            if summary.get(k)]
    for k in ("epochs", "epochs_fgo", *hard, "n_obs", "n_excluded", "wall_s", "command_s", "epochs_per_s",
              "realtime_factor",
              "h_rmse_m", "h_p50_m", "h_p95_m", "h_max_m", "diverged", "resets"):
        if k in summary:
            v = summary[k]
            tab.add_row(k, f"{v:.2f}" if isinstance(v, float) else str(v))
    console.print(tab)
    if out is not None:
        console.print(f"wrote {out}/trajectory.csv, excluded.csv, summary.json")
    if cfg.save_rrd is not None:
        viewer = Path(sys.executable).parent / "rerun"  # installed with rerun-sdk, beside this Python
        console.print(f"wrote {cfg.save_rrd} (open it: {viewer if viewer.exists() else 'rerun'} {cfg.save_rrd})")
    if cfg.mcap_out is not None:
        console.print(f"wrote {cfg.mcap_out} (the log plus /estimate/{gate.name}, foxglove.LocationFix)")
    return summary


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-run`` (console script ``fgo-run = "plumbing.cli_support:fgo_run"``, which calls this)."""
    return cli_main("fgo-run", build_parser, lambda args: run_pipeline(RunConfig.from_args(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
