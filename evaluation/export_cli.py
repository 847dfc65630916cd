"""``fgo-export``: a run's trajectory as KML, GPX, NMEA and RTKLIB ``.pos`` (evaluation.export)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from plumbing.cli_support import cli_main
from plumbing.cli_types import FgoArgumentParser

__all__ = ["main", "build_parser"]

_EXAMPLES = """examples:
  # every format, written beside the run's trajectory.csv
  fgo-run --gate raim berlin.mcap --out out/berlin_raim
  fgo-export out/berlin_raim
  #   -> out/berlin_raim/trajectory.kml, .gpx, .nmea, .pos

  # some formats of an fgo-spp result, into another folder, with one KML point per epoch
  fgo-export out/spp_walk/trajectory.csv --format kml,pos --out out/exports --kml-points

  # only the NMEA sentences, e.g. to replay into a tool that takes a receiver's NMEA stream
  fgo-export out/berlin_raim --format nmea --out out/nmea --force

formats:
  kml   Google Earth / QGIS: a LineString (altitude mode absolute), --kml-points adds time-stamped points
  gpx   GPX 1.1, one track of one segment, UTC times, satellites and fix per point
  nmea  NMEA 0183 GGA + RMC per epoch (talker GN, CR LF), UTC = GPS time - leap seconds of the date;
        GGA quality 1 (GNSS fix) or 6 (dead reckoning: smoother status predicted/reset),
        RMC speed/course from the trajectory's velocity where it has one
  pos   RTKLIB .pos in GPST (Q 5 single, 7 dead reckoning; ns; sdn/sde/sdu when the input has them, else 0)

Heights are WGS-84 ellipsoidal in every format; no geoid model is applied, so viewers that take
GPX ele / KML absolute / GGA altitude as above sea level show the track higher by the geoid
undulation (GGA writes geoid separation 0 to say so). Rows without a position and repeated
epochs are left out. Existing exports are not overwritten without --force.
"""


def build_parser() -> argparse.ArgumentParser:
    from evaluation.export import EXPORT_FORMATS

    p = FgoArgumentParser(prog="fgo-export", formatter_class=argparse.RawDescriptionHelpFormatter,
                          description="Write an fgo-run / fgo-spp trajectory as KML, GPX, NMEA (GGA+RMC) "
                                      "and RTKLIB .pos.",
                          epilog=_EXAMPLES)
    p.add_argument("run", type=Path, help="fgo-run / fgo-spp output folder (its trajectory.csv) or the CSV itself")
    p.add_argument("--format", default=",".join(EXPORT_FORMATS), metavar="LIST",
                   help="comma-separated formats from %s (default: all)" % ",".join(EXPORT_FORMATS))
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: the folder of the trajectory.csv); files are named after "
                        "the CSV: trajectory.kml, ...")
    p.add_argument("--kml-points", action="store_true", help="KML: add one time-stamped point per epoch")
    p.add_argument("--force", action="store_true", help="overwrite existing exports")
    p.add_argument("-v", "--verbose", action="store_true", help="log what is read and written")
    p.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-export``."""
    return cli_main("fgo-export", build_parser, _export, argv)


def _export(args: argparse.Namespace) -> None:
    from evaluation.export import parse_formats, read_trajectory, write_export
    from plumbing.products import OutputSet

    formats = parse_formats(args.format)
    # The input first: a typo in its path is the likelier mistake, and nothing is created.
    track = read_trajectory(args.run)
    out_dir = args.out if args.out is not None else track.source.parent
    names = {f: f"{track.source.stem}.{f.value}" for f in formats}
    outs = OutputSet(force=args.force)
    outs.folder(out_dir, list(names.values()))
    run_name = track.source.parent.name or track.source.stem
    with outs.writing():
        write_export(track, {f: outs.path(out_dir / n) for f, n in names.items()}, name=run_name,
                     kml_points=args.kml_points)
    skipped = track.n_rows - len(track)
    print(f"wrote {', '.join(str(out_dir / names[f]) for f in formats)} "
          f"({len(track)} epochs; {skipped} of {track.n_rows} rows without a position or repeated, left out)",
          file=sys.stderr)


if __name__ == "__main__":  # python -m evaluation.export_cli
    raise SystemExit(main())
