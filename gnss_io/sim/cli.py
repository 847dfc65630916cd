"""``fgo-sim``: simulate an urban drive and write it as a labelled fgo MCAP log.

The command line only parses, builds a :class:`~gnss_io.sim.scenario.SimConfig` and calls
:func:`~gnss_io.sim.scenario.simulate` and :func:`gnss_io.log.write_log`.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from plumbing.cli_support import cli_main, parse_triplet
from plumbing.cli_types import FgoArgumentParser, float_in, int_in
from plumbing.errors import InputError
from gnss_io.log import check_output_path, write_log
from gnss_io.sim.constellation import SYSTEMS
from gnss_io.sim.presets import PRESETS
from gnss_io.sim.scenario import DEFAULT_ORIGIN_LLA, SimConfig, simulate
from gnss_io.types import gps_seconds

__all__ = ["main", "build_parser", "config_from_args"]

logger = logging.getLogger(__name__)

_EXAMPLES = """\
examples:
  # 10 minutes through a European city centre, seed 1
  fgo-sim --preset urban --duration 600 --seed 1 -o urban_s1.mcap

  # high-rise district at 5 Hz, GPS and Galileo only
  fgo-sim --preset deep_urban --duration 300 --seed 7 --rate 5 --systems GE -o deep.mcap

  # the real broadcast sky of 2016-06-06 over Potsdamer Platz, at the time of the smartLoc drive
  D=../shared/data/berlin_potsdamer_platz
  fgo-sim --preset urban --duration 300 --nav $D/brdc1580.16n $D/brdc1580.16g \\
      --origin 52.5046,13.3737,74 --start 1900,126640 -o berlin_sky.mcap

  # your own buildings (GeoJSON polygons with a height, plus LineString roads)
  fgo-sim --preset urban --buildings city.geojson --origin 50.7753,6.0839,170 -o aachen.mcap
"""


def _preset_help() -> str:
    lines = ["presets:"]
    for name, p in PRESETS.items():
        wrapped = textwrap.wrap(p.summary, width=72)
        lines.append(f"  {name:<11} {wrapped[0]}")
        lines += [f"  {'':<11} {w}" for w in wrapped[1:]]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = FgoArgumentParser(
        prog="fgo-sim", formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(
            "Simulate a car drive through a 3D city: ray-traced NLOS and multipath GNSS observations "
            "(GPS L1, Galileo E1, BeiDou B1I, GLONASS G1), a 100 Hz MEMS IMU and ground truth, written "
            "as one fgo MCAP log with NLOS labels (docs/simulator.md).", width=80),
        epilog=_preset_help() + "\n\n" + _EXAMPLES)
    parser.add_argument("--preset", choices=list(PRESETS), default="urban", help="scenario (see below; default %(default)s)")
    parser.add_argument("--duration", type=float_in(0.0, 86400.0, lo_open=True), default=60.0, metavar="S", help="seconds of driving (default %(default)s)")
    parser.add_argument("--seed", type=int_in(0, 2**32 - 1), default=0, metavar="N",
                        help="random seed: city, route, sky and noise all follow from it (default %(default)s)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="output MCAP log")
    parser.add_argument("--rate", type=float_in(0.0, 100.0, lo_open=True), default=10.0, metavar="HZ",
                        help="GNSS epoch rate; must divide the 100 Hz IMU rate (default %(default)s)")
    parser.add_argument("--buildings", type=Path, metavar="FILE.geojson",
                        help="GeoJSON with building polygons (height property) and LineString roads, "
                             "instead of the preset's procedural city")
    parser.add_argument("--nav", type=Path, nargs="+", action="extend", default=[], metavar="FILE",
                        help="RINEX navigation file(s): use their real broadcast orbits instead of nominal constellations")
    parser.add_argument("--origin", metavar="LAT,LON,H",
                        help=f"scene origin, degrees and ellipsoidal metres at ground level "
                             f"(default {','.join(f'{v:g}' for v in DEFAULT_ORIGIN_LLA)}, Potsdamer Platz)")
    parser.add_argument("--start", metavar="GPS_WEEK,TOW",
                        help="start time (default: 2026-01-05 11:00 GPST, or the middle of the --nav files)")
    parser.add_argument("--systems", default="".join(SYSTEMS), metavar="LETTERS",
                        help="constellations: any of G (GPS), E (Galileo), C (BeiDou), R (GLONASS) (default %(default)s)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing output")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return parser


def _parse_start(text: str) -> float:
    try:
        week_s, tow_s = text.split(",")
        week, tow = int(week_s), float(tow_s)
    except ValueError:
        raise InputError(f"--start: expected GPS_WEEK,TOW (e.g. 1900,126640), got {text!r}") from None
    if week < 0 or not (0.0 <= tow < 604800.0):
        raise InputError(f"--start: week must be ≥ 0 and time of week in [0, 604800), got {text!r}")
    return float(gps_seconds(week, tow))


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """Turn parsed arguments into a validated :class:`SimConfig` (InputError on bad values)."""
    origin = None
    if args.origin is not None:
        origin = parse_triplet(args.origin, "--origin")
        if not (-90.0 <= origin[0] <= 90.0 and -180.0 <= origin[1] <= 360.0 and -500.0 < origin[2] < 9000.0):
            raise InputError(f"--origin {args.origin!r}: latitude, longitude or height out of range")
    elif args.buildings is not None:
        from gnss_io.sim.city import geojson_centroid_lla

        origin = geojson_centroid_lla(args.buildings)
        logger.warning("no --origin: using the footprints' centroid %.6f,%.6f at height 0 m", origin[0], origin[1])
    systems = tuple(dict.fromkeys(args.systems.upper()))
    if not systems or set(systems) - set(SYSTEMS):
        raise InputError(f"--systems {args.systems!r}: use letters from {''.join(SYSTEMS)}")
    for p in args.nav:
        if not Path(p).is_file():
            raise InputError(f"{p}: no such navigation file")
    if args.buildings is not None and not Path(args.buildings).is_file():
        raise InputError(f"{args.buildings}: no such file")
    if not math.isfinite(args.duration):
        raise InputError("--duration must be finite")
    return SimConfig(
        preset=args.preset, duration_s=args.duration, seed=args.seed, rate_hz=args.rate,
        start_gps_s=_parse_start(args.start) if args.start else None, origin_lla=origin,
        buildings_path=args.buildings, nav_paths=tuple(args.nav), systems=systems,
    ).validated()


def _run(args: argparse.Namespace) -> None:
    cfg = config_from_args(args)
    check_output_path(args.out, force=args.force)  # fail before minutes of work, not after
    from tqdm import tqdm

    t_start = time.perf_counter()
    n_total = int(round(cfg.duration_s * cfg.rate_hz)) + 1
    with tqdm(total=n_total, unit="epoch", desc="fgo-sim", disable=args.no_progress or None,
              file=sys.stderr, leave=False) as bar:
        def progress(done: int, _total: int) -> None:
            bar.update(done - bar.n)
        result = simulate(cfg, progress=progress)
    write_log(args.out, result.log, force=args.force)
    elapsed = time.perf_counter() - t_start
    lab = result.log.labels
    n_obs = result.log.obs.n_obs
    nlos = float(np.mean(lab.nlos == 1)) if n_obs else 0.0
    print(f"fgo-sim: wrote {args.out}: {cfg.preset}, {cfg.duration_s:g} s, {result.log.obs.n_epochs} epochs, "
          f"{n_obs} observations ({100 * nlos:.1f} % NLOS), {len(result.log.imu)} IMU samples "
          f"in {elapsed:.1f} s", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-sim``; returns the exit code (1 on bad input, one error line)."""
    return cli_main("fgo-sim", build_parser, _run, argv)


if __name__ == "__main__":
    sys.exit(main())
