"""``fgo-label``: parse arguments, build a :class:`~epochs.labelling.LabelConfig`, call the labeller."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

from plumbing.cli_support import cli_main, parse_triplet
from plumbing.cli_types import FgoArgumentParser, finite_triplet, float_in, positive_float
from plumbing.errors import InputError

__all__ = ["build_parser", "main"]

logger = logging.getLogger(__name__)

_EXAMPLES = """examples:
  # a simulated drive (its ray-traced labels replaced: compare them first with the labeller's)
  fgo-label deep.mcap -o deep_labelled.mcap --replace-labels

  # a real drive with an RTK / INS reference in /ground_truth
  fgo-label walk.mcap -o walk_labelled.mcap

  # a static receiver at a surveyed point (fgo-convert --truth-static takes the same LAT,LON,H)
  fgo-label hk.mcap -o hk_labelled.mcap --truth-static 22.299915404,114.177707462,4.89

  # satellite states from precise orbits and clocks for the labels (the output keeps the log's own)
  fgo-label berlin.mcap -o berlin_labelled.mcap --sp3 gbm19001.sp3

what it does (docs/gates.md, "Labels from a reference trajectory"):
  error = corrected pseudorange - range from the reference antenna - receiver clock and
  inter-system biases (estimated robustly: densest window of the trusted satellites per epoch,
  robust local-line fit over time, clock jumps split the fit); NLOS where error >= --nlos-above-m,
  LOS where |error| <= --los-below-m, unknown between. The labels go to /labels/nlos with the
  source 'reference-residual'. The reference must be accurate to centimetres-decimetres (RTK,
  GNSS/INS, a surveyed point): a metre-level reference makes the labels unusable.
"""


def build_parser() -> argparse.ArgumentParser:
    from epochs.labelling import LabelConfig

    d = LabelConfig()
    p = FgoArgumentParser(prog="fgo-label", formatter_class=argparse.RawDescriptionHelpFormatter,
                          description="Label every observation of an fgo log LOS/NLOS, with its pseudorange error, "
                                      "from the log's reference trajectory.", epilog=_EXAMPLES)
    p.add_argument("log", type=Path, help="fgo MCAP log with a reference (/ground_truth) or --truth-static")
    p.add_argument("-o", "--out", type=Path, required=True, help="output MCAP log: the input with the new labels")
    p.add_argument("--truth-static", metavar="LAT,LON,H", type=finite_triplet,
                   help="reference antenna position for every epoch (degrees, ellipsoidal metres) of a static "
                        "receiver; replaces the log's own reference")
    p.add_argument("--nlos-above-m", type=positive_float, default=d.nlos_above_m, metavar="M",
                   help="error at or above which an observation is NLOS (default %(default)s m)")
    p.add_argument("--los-below-m", type=positive_float, default=d.los_below_m, metavar="M",
                   help="|error| at or below which it is LOS; between the two: unknown (default %(default)s m)")
    p.add_argument("--elevation-mask-deg", type=float_in(-90.0, 90.0, hi_open=True), default=d.elevation_mask_deg,
                   metavar="DEG", help="no label below this elevation, seen from the reference (default %(default)s)")
    p.add_argument("--nlos-sigma-factor", type=float_in(0.0, 1e3), default=d.nlos_sigma_factor, metavar="K",
                   help="where the receiver reports a pseudorange standard deviation (u-blox prStdev), NLOS also "
                        "needs error >= K times it; 0: off (default %(default)s)")
    p.add_argument("--sp3", type=Path, nargs="+", action="extend", default=[], metavar="FILE",
                   help="precise orbit (SP3) file(s): satellite positions and clocks for the labels (broadcast "
                        "GLONASS clocks are off by metres); the output log keeps its own satellite source")
    p.add_argument("--clk", type=Path, nargs="+", action="extend", default=[], metavar="FILE",
                   help="RINEX clock file(s) with --sp3: their clocks where they cover a satellite")
    p.add_argument("--replace-labels", action="store_true",
                   help="the log has labels already (simulator, smartLoc): replace them")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return p


def _run(args: argparse.Namespace) -> None:
    import numpy as np

    from epochs.labelling import LabelConfig, label_log
    from gnss_io.log import check_output_path, read_log, write_log
    from gnss_io.readers.truth import static_truth

    config = LabelConfig(nlos_above_m=args.nlos_above_m, los_below_m=args.los_below_m,
                         elevation_mask_deg=args.elevation_mask_deg, nlos_sigma_factor=args.nlos_sigma_factor)
    check_output_path(args.out, force=args.force)  # before the work, nothing created
    t0 = time.perf_counter()
    log = read_log(args.log)
    if log.labels is not None and not args.replace_labels:
        raise InputError(f"{args.log}: has labels already ({len(log.labels)} rows, source "
                         f"{log.labels.source.value or 'unknown'!r}): give --replace-labels to replace them")
    reference = None
    info = log.info
    if args.truth_static is not None:
        llh = parse_triplet(args.truth_static, "--truth-static")
        reference = static_truth(*llh, log.obs.epoch_t_gps_s)
        if log.truth is None:  # the labelled log keeps its reference: the point, as fgo-convert stores it
            log = replace(log, truth=reference)
            info = replace(info, extra={**info.extra, "truth_point": "antenna",
                                        "truth_static_llh": ",".join(f"{v:.9f}" for v in llh)})
        else:
            logger.warning("%s: labelling against --truth-static, not the log's own reference (which the output "
                           "keeps)", args.log)
    satellites = log
    if args.sp3 or args.clk:
        # gnss_io.convert is the one home of "precise products onto a log" (fgo-convert --sp3 uses it)
        from gnss_io.convert import SideInputs, attach_precise

        satellites = attach_precise(log, SideInputs(sp3=tuple(args.sp3), clk=tuple(args.clk)))
        info = replace(info, extra={**info.extra, "label_sp3": ",".join(p.name for p in [*args.sp3, *args.clk])})
    result, labels = label_log(satellites, config=config, reference=reference, name=str(args.log))
    info = replace(info, extra={**info.extra, "label_config": json.dumps(asdict(config))})
    write_log(args.out, replace(log, labels=labels, info=info), force=args.force)
    fit, n = result.clock, len(labels)
    c = {"nlos": int(np.sum(labels.nlos == 1)), "los": int(np.sum(labels.nlos == 0)),
         "unknown": int(np.sum(labels.nlos == -1))}
    pct = {k: 100.0 * v / n if n else 0.0 for k, v in c.items()}
    biases = ", ".join(f"{g} {b:+.2f}" for g, b in zip(fit.groups.tolist(), fit.isb_m.tolist()) if np.isfinite(b))
    print(f"fgo-label: wrote {args.out}: {n} labels: NLOS {c['nlos']} ({pct['nlos']:.1f} %), LOS {c['los']} "
          f"({pct['los']:.1f} %), unknown {c['unknown']} ({pct['unknown']:.1f} %); clock fitted at "
          f"{fit.epochs_with_clock}/{len(fit.clock_m)} epochs, scatter {fit.scatter_m:.2f} m, {fit.n_jumps} jumps, "
          f"biases [m] {biases}; in {time.perf_counter() - t0:.1f} s", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-label``; returns the exit code (1 on bad input, one error line)."""
    return cli_main("fgo-label", build_parser, _run, argv)


if __name__ == "__main__":
    sys.exit(main())
