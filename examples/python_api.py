"""The library without the commands: read a log, make a gate, run the smoother, evaluate (docs/python_api.md).

Run from the repository root::

    python examples/python_api.py                      # simulates 60 s of urban driving first
    python examples/python_api.py out/demo.mcap --gate raim
    python examples/python_api.py out/demo.mcap --gate examples.custom_gate:MyGate

Prints the gate, the epochs, how many observations the gate excluded and the horizontal
error figures against the log's reference (``h_rmse_m`` ...); a log without a reference
gets no error figures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gnss_io.metrics import error_stats_m
from fgo.run import run_fgo
from fgo.config import FgoConfig
from fgo.summary import run_errors_m, summarize
from gate.base import make_gate
from plumbing.errors import FgoError
from gnss_io.log import read_log
from gnss_io.sim.scenario import SimConfig, simulate


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", nargs="?", type=Path, help="fgo MCAP log (default: simulate 60 s of 'urban', seed 1)")
    p.add_argument("--gate", default="raim", help="gate name or package.module:Class (default %(default)s)")
    args = p.parse_args(argv)
    try:
        # 1. a log: the one format every reader and the simulator produce (gnss_io.types.GnssLog)
        if args.log is not None:
            log = read_log(args.log)
        else:
            log = simulate(SimConfig(preset="urban", duration_s=60.0, seed=1, rate_hz=1.0)).log
        # 2. a gate, by registry name, entry point or module:Class (gate.base.make_gate)
        gate = make_gate(args.gate)
        # 3. the smoother over every epoch (the defaults of fgo-run; FgoConfig holds them all)
        result = run_fgo(log, gate, FgoConfig())
    except FgoError as err:  # bad input: one line, like the commands
        print(f"python_api: error: {err}", file=sys.stderr)
        return 1
    # 4. evaluation: horizontal error per epoch against the reference, then its statistics
    h_err_m, _online = run_errors_m(result, log)
    stats = error_stats_m(h_err_m)
    summary = summarize(result, log)  # fgo-run writes summary.to_dict() as summary.json
    print(f"gate {summary.gate}: {summary.epochs} epochs, {summary.n_excluded} of "
          f"{summary.n_obs} observations excluded")
    if stats.n_matched:
        print(f"h_rmse_m {stats.h_rmse_m:.2f}  h_p50_m {stats.h_p50_m:.2f}  h_p95_m {stats.h_p95_m:.2f}  "
              f"h_max_m {stats.h_max_m:.2f}  ({stats.n_matched} epochs with a reference)")
    else:
        print("no reference in the log: no error figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())
