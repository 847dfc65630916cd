"""``fgo-convert`` and ``fgo-spp``: parse arguments, build a config, call the library."""

from __future__ import annotations

import argparse
import contextlib
import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from plumbing.cli_support import cli_main, parse_triplet
from plumbing.cli_types import FgoArgumentParser, finite_float, finite_triplet, float_in
from plumbing.errors import InputError
from gnss_io.readers.imu import ImuCsvFormat
from gnss_io.readers.truth import TRUTH_FORMATS, TruthFormat, parse_truth_columns

__all__ = ["convert_main", "spp_main", "build_convert_parser", "build_spp_parser"]

logger = logging.getLogger(__name__)

_CONVERT_EXAMPLES = """examples:
  # smartLoc Berlin drive: RINEX 2.11 + GPS/GLONASS nav, libRSF truth and odometry
  D=../shared/data/berlin_potsdamer_platz
  fgo-convert rinex $D/Berlin_Potsdamer_Platz.obs $D/brdc1580.16n $D/brdc1580.16g \\
      --truth $D/ground_truth_librsf.txt --truth-time-offset 126641.7 \\
      --odometry $D/librsf_input_preprocessed.txt -o berlin.mcap

  # u-blox stream with its own ephemerides, RTK reference and IMU (rtklibexplorer walk)
  W=../shared/data/walk_0827
  # (its .pos heights are above sea level: N = -21.39 m there, from the receiver's NAV-PVT)
  fgo-convert ubx $W/gnss_1730.ubx --truth $W/gnss_1730_sf.pos --truth-height-offset -21.387 \\
      --imu $W/imu_1730_sf.csv --imu-rpy-deg 180,0,-90 -o walk.mcap

  # static u-blox F9P in Hong Kong (RINEX 3.02): the surveyed point is the reference for every epoch
  H=../shared/data/hk_tst_static_2020
  fgo-convert rinex $H/2020_06_03_TST_03.obs $H/hksc155d.20n $H/hksc155d.20g $H/hksc155d.20l \\
      --truth-static 22.299915404,114.177707462,4.89 -o hk.mcap
  # (or --truth $H/groundTruth_TST.csv: headerless tow,tow,lat,lon,h, the week from the observations;
  #  it covers only 157 s of the 986 s)

  # any other delimited reference: name its columns
  fgo-convert rinex ... --truth ref.txt --truth-columns tow=0,lat=1,lon=2,h=3 --truth-delimiter ';'

  # precise orbits instead of (or next to) broadcast ones: SP3 (+ RINEX clock files, optional);
  # navigation files are then optional and serve the ionosphere, GLONASS channels, group delays
  fgo-convert rinex $D/Berlin_Potsdamer_Platz.obs --sp3 $D/gbm19001.sp3 -o berlin_sp3.mcap
  fgo-convert rinex $D/Berlin_Potsdamer_Platz.obs $D/brdc1580.16n $D/brdc1580.16g --sp3 $D/gbm19001.sp3 \\
      [--clk igs19001.clk] -o berlin_sp3_iono.mcap

  # smartLoc RXM-RAWX table with NLOS labels
  fgo-convert smartloc $D/nlos_labels_rxm_rawx_first60s.csv --nav $D/brdc1580.16n --nav $D/brdc1580.16g -o labels.mcap

  # Android GnssLogger log, Decimeter Challenge satellites and reference (or --nav for any phone log;
  # --truth also takes the phone's NMEA file)
  A=../shared/data/android_gnsslogger/gsdc2023_pixel7pro
  fgo-convert android $A/gnss_log.txt --gsdc-satellites $A/device_gnss.csv --truth $A/ground_truth.csv -o phone.mcap

  # ROS 1 .bag or ROS 2 bag (folder, .mcap, .db3): u-blox or gnss_comm (GVINS) messages, Imu, NavSatFix;
  # topics found by message type, --topic picks one of several
  fgo-convert rosbag walk.bag --topic imu=/imu/data --imu-rpy-deg 180,0,-90 -o walk_bag.mcap
"""


def _add_side_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--out", required=True, type=Path, help="output MCAP log")
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--truth", type=Path,
                   help="reference trajectory, format detected: libRSF point3 lines, RTKLIB .pos (GPST), CSV with a "
                        "header (week,tow,lat,lon,h or 'GPS TOW (s),GPS Week,Latitude (deg),...'), headerless "
                        "week,tow,lat,lon,h or tow,tow,lat,lon,h, NovAtel Inertial Explorer export "
                        "(Week GPSTime Lat(D M S) Lon(D M S) H-Ell); a missing week comes from the observations")
    p.add_argument("--truth-format", choices=TRUTH_FORMATS, default="auto",
                   help="force the --truth format instead of detecting it (default %(default)s)")
    p.add_argument("--truth-columns", metavar="week=I,tow=J,lat=K,lon=L,h=M",
                   help="0-based columns of a delimited --truth file of any other layout (week optional: then the "
                        "week of the observations); implies --truth-format columns")
    p.add_argument("--truth-angle-unit", choices=("deg", "dms"), default="deg",
                   help="with --truth-columns: latitude/longitude in degrees or 'D M S.sss' (signed or N/S/E/W; "
                        "three fields from the given column when whitespace-delimited) (default %(default)s)")
    p.add_argument("--truth-delimiter", metavar="C",
                   help="with --truth-columns: field delimiter, one character or tab/space (default: comma, "
                        "semicolon or whitespace, from the first data line)")
    p.add_argument("--truth-static", metavar="LAT,LON,H",
                   help="a surveyed point (degrees, metres above the WGS-84 ellipsoid) as the reference at every "
                        "observation epoch, for a static receiver; instead of --truth")
    p.add_argument("--truth-time-offset", type=finite_float, default=0.0, metavar="S",
                   help="for libRSF files with relative time: GPS time of week = t + S")
    p.add_argument("--truth-height-offset", type=float_in(-1000.0, 1000.0), default=0.0, metavar="M",
                   help="add M to reference heights (the geoid undulation, when heights are above sea level)")
    p.add_argument("--odometry", type=Path, help="libRSF file with odom3 lines (speed, yaw rate)")
    p.add_argument("--odometry-time-offset", type=finite_float, default=None, metavar="S",
                   help="like --truth-time-offset for the odometry file (default: the truth offset)")
    p.add_argument("--imu", type=Path, help="IMU CSV (default layout: GPST s since 1970, ax,ay,az [g], gx,gy,gz [rad/s])")
    p.add_argument("--imu-columns", default="0,1,2,3,4,5,6", metavar="T,AX,AY,AZ,GX,GY,GZ",
                   help="0-based columns of time, accelerometer and gyroscope (default %(default)s)")
    p.add_argument("--imu-time", choices=("unix_gps", "gps", "unix_utc"), default="unix_gps",
                   help="IMU time scale: GPST seconds since 1970 (default), since 1980-01-06, or Unix UTC")
    p.add_argument("--imu-accel-unit", choices=("g", "mps2"), default="g",
                   help="accelerometer unit of the IMU CSV: g or m/s² (default %(default)s; checked against gravity)")
    p.add_argument("--imu-gyro-unit", choices=("radps", "degps"), default="radps",
                   help="gyroscope unit of the IMU CSV: rad/s or deg/s (default %(default)s)")
    p.add_argument("--imu-rpy-deg", type=finite_triplet, default="0,0,0", metavar="R,P,Y",
                   help="IMU roll,pitch,yaw (deg) relative to a forward-right-down body (rtklibexplorer convention)")
    p.add_argument("--lever", type=finite_triplet, default="0,0,0", metavar="X,Y,Z",
                   help="antenna position relative to the IMU in the forward-left-up body frame, metres")
    p.add_argument("--sp3", type=Path, nargs="+", action="extend", default=[], metavar="FILE",
                   help="precise orbits and clocks (SP3-a/b/c/d, GPS time; several files are merged): the "
                        "satellite source for the satellites they cover, broadcast records for the rest; "
                        "centre-of-mass positions (no antenna offset applied), IGS clocks + relativity + "
                        "broadcast group delay (if the log has broadcast records)")
    p.add_argument("--clk", type=Path, nargs="+", action="extend", default=[], metavar="FILE",
                   help="RINEX clock files (30 s / 5 s satellite clocks, AS records); preferred over the SP3 "
                        "clocks where they cover a satellite (needs --sp3)")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar or spinner (never drawn into a pipe or a file anyway)")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")


def build_convert_parser() -> argparse.ArgumentParser:
    parser = FgoArgumentParser(
        prog="fgo-convert", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Convert receiver files into one fgo MCAP log (see docs/log_format.md).",
        epilog=_CONVERT_EXAMPLES)
    sub = parser.add_subparsers(dest="format", required=True, metavar="{rinex,ubx,smartloc,android,rosbag}")
    r = sub.add_parser("rinex", help="RINEX 2.11/3.x observation + navigation files",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_CONVERT_EXAMPLES)
    r.add_argument("obs", type=Path, help="RINEX observation file")
    r.add_argument("nav", type=Path, nargs="*",
                   help="RINEX navigation file(s): GPS .n, GLONASS .g, mixed .rnx (optional with --sp3; "
                        "give them before the options)")
    _add_side_options(r)
    r.add_argument("--accept-truncated", action="store_true",
                   help="observation or navigation files cut short: use their complete epochs/records (one "
                        "warning each) instead of refusing them")
    u = sub.add_parser("ubx", help="u-blox UBX stream (RXM-RAWX + RXM-SFRBX)",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_CONVERT_EXAMPLES)
    u.add_argument("ubx", type=Path, help="UBX file")
    u.add_argument("--nav", type=Path, action="append", default=[], help="extra RINEX navigation file (repeatable)")
    _add_side_options(u)
    u.add_argument("--accept-truncated", action="store_true",
                   help="a stream cut inside a UBX frame (or --nav files cut short): use the complete messages "
                        "before the cut (one warning) instead of refusing the file")
    s = sub.add_parser("smartloc", help="smartLoc RXM-RAWX CSV with NLOS labels and reference",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_CONVERT_EXAMPLES)
    s.add_argument("table", type=Path, help="smartLoc ;-separated RXM-RAWX table")
    s.add_argument("--nav", type=Path, action="append", default=[],
                   help="RINEX navigation file (repeatable; required unless --sp3 is given)")
    _add_side_options(s)
    s.add_argument("--accept-truncated", action="store_true",
                   help="navigation files cut short: use their complete records (one warning) instead of "
                        "refusing them")
    a = sub.add_parser("android", help="Android GnssLogger text log (Raw rows: pseudoranges from receiver and "
                                       "satellite times, Doppler, C/N0, carrier phase)",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_CONVERT_EXAMPLES)
    a.add_argument("txt", type=Path, help="GnssLogger .txt log (with '# Raw,...' header and Raw rows)")
    a.add_argument("--nav", type=Path, action="append", default=[],
                   help="RINEX navigation file of the log's day (repeatable); or --sp3, or --gsdc-satellites")
    a.add_argument("--gsdc-satellites", type=Path, default=None, metavar="DEVICE_GNSS_CSV",
                   help="Smartphone Decimeter Challenge device_gnss.csv of the same drive: the organisers' "
                        "satellite positions, clocks, inter-signal biases and ionosphere as the satellite source "
                        "(band-1 signals; without --nav/--sp3)")
    _add_side_options(a)
    a.add_argument("--accept-truncated", action="store_true",
                   help="a log whose last line is cut short (or --nav files cut short): keep the complete rows/"
                        "records (one warning) instead of refusing the file")
    b = sub.add_parser("rosbag", help="ROS 1 .bag or ROS 2 bag (folder, .mcap, .db3): ublox_msgs RxmRAWX/RxmSFRBX "
                                      "or gnss_comm GnssMeasMsg/GnssEphemMsg/GnssGloEphemMsg, sensor_msgs Imu "
                                      "and NavSatFix (reference)",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=_CONVERT_EXAMPLES)
    b.add_argument("bag", type=Path, help="ROS 1 .bag file, ROS 2 bag folder (metadata.yaml) or .mcap/.db3 file")
    b.add_argument("--topic", action="append", default=[], metavar="KIND=NAME",
                   help="read KIND from topic NAME instead of the one topic of its message type (repeatable); "
                        "kinds (gnss_io.readers.rosbag.MESSAGE_TYPES): rawx (RxmRAWX), sfrbx (RxmSFRBX), gnss_meas "
                        "(GnssMeasMsg), gnss_ephem (GnssEphemMsg), glo_ephem (GnssGloEphemMsg), iono "
                        "(StampedFloat64Array), imu (Imu), fix (NavSatFix)")
    b.add_argument("--nav", type=Path, action="append", default=[],
                   help="extra RINEX navigation file (repeatable; needed when the bag has no ephemerides)")
    _add_side_options(b)
    b.add_argument("--accept-truncated", action="store_true",
                   help="--nav files cut short: use their complete records (one warning) instead of refusing them")
    return parser


def _topic_overrides(items: list[str]) -> dict[str, str]:
    """``--topic KIND=NAME`` options -> {kind: topic}; a kind given twice is an error."""
    out: dict[str, str] = {}
    for item in items:
        kind, sep, topic = item.partition("=")
        if not sep or not kind or not topic:
            raise InputError(f"--topic {item!r}: expected KIND=NAME, e.g. imu=/imu/data")
        if kind in out:
            raise InputError(f"--topic: kind {kind!r} given twice ({out[kind]}, {topic})")
        out[kind] = topic
    return out


def _side_inputs(args: argparse.Namespace):
    from gnss_io.convert import SideInputs

    try:
        cols = [int(c) for c in args.imu_columns.split(",")]
    except ValueError:
        raise InputError(f"--imu-columns: expected 7 integers, got {args.imu_columns!r}") from None
    if len(cols) != 7:
        raise InputError(f"--imu-columns: expected 7 integers, got {args.imu_columns!r}")
    fmt = ImuCsvFormat(time_col=cols[0], accel_cols=tuple(cols[1:4]), gyro_cols=tuple(cols[4:7]),
                       time_scale=args.imu_time, accel_unit=args.imu_accel_unit, gyro_unit=args.imu_gyro_unit)
    if args.truth_static is not None and args.truth is not None:
        raise InputError("--truth and --truth-static: give one reference, not both")
    truth_columns = None
    if args.truth_columns is not None:
        truth_columns = parse_truth_columns(args.truth_columns, angle_unit=args.truth_angle_unit,
                                            delimiter=args.truth_delimiter)
    elif args.truth_angle_unit != "deg" or args.truth_delimiter is not None:
        raise InputError("--truth-angle-unit and --truth-delimiter go with --truth-columns")
    if truth_columns is not None and args.truth_format not in ("auto", "columns"):
        raise InputError(f"--truth-columns cannot be used with --truth-format {args.truth_format}")
    if args.truth is None and (truth_columns is not None or args.truth_format != "auto"):
        raise InputError("--truth-format/--truth-columns describe a --truth file; none was given")
    truth_static = parse_triplet(args.truth_static, "--truth-static") if args.truth_static is not None else None
    return SideInputs(truth=args.truth, truth_time_offset_s=args.truth_time_offset,
                      truth_height_offset_m=args.truth_height_offset, truth_format=TruthFormat(args.truth_format),
                      truth_columns=truth_columns, truth_static_llh=truth_static, imu=args.imu, imu_format=fmt,
                      imu_rpy_deg=parse_triplet(args.imu_rpy_deg, "--imu-rpy-deg"),
                      lever_body_m=parse_triplet(args.lever, "--lever"), odometry=args.odometry,
                      odometry_time_offset_s=args.odometry_time_offset, sp3=tuple(args.sp3),
                      clk=tuple(args.clk))


def convert_main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-convert``."""
    return cli_main("fgo-convert", build_convert_parser, _convert, argv)


def _convert(args: argparse.Namespace) -> None:
    from rich.console import Console

    from gnss_io import convert
    from gnss_io.log import check_output_path, write_log

    check_output_path(args.out, force=args.force)
    side = _side_inputs(args)
    console = Console(stderr=True, soft_wrap=True)  # a line stays one line in a pipe or a log file

    def status(text: str):  # a spinner on a terminal only (rich draws none into a pipe), none with --no-progress
        return contextlib.nullcontext() if args.no_progress else console.status(text)

    t0 = time.perf_counter()
    with status(f"reading {args.format} input..."):
        if args.format == "rinex":
            log = convert.from_rinex(args.obs, args.nav, side, accept_truncated=args.accept_truncated)
        elif args.format == "ubx":
            log = convert.from_ubx(args.ubx, args.nav, side, accept_truncated=args.accept_truncated,
                                   progress=not args.no_progress)
        elif args.format == "rosbag":
            log = convert.from_rosbag(args.bag, args.nav, side, topics=_topic_overrides(args.topic),
                                      accept_truncated=args.accept_truncated)
        elif args.format == "android":
            log = convert.from_android(args.txt, args.nav, side, gsdc_satellites=args.gsdc_satellites,
                                       accept_truncated=args.accept_truncated)
        else:
            log = convert.from_smartloc(args.table, args.nav, side,
                                          accept_truncated=args.accept_truncated)
    t_read = time.perf_counter() - t0
    with status(f"writing {args.out} ({log.obs.n_epochs} epochs)..."):
        write_log(args.out, log, force=args.force)
    dt = time.perf_counter() - t0
    parts = [f"{log.obs.n_epochs} epochs", f"{log.obs.n_obs} observations", f"{len(log.ephemerides)} ephemerides"]
    for name in ("truth", "imu", "odometry", "labels", "precise_orbits", "precise_clocks"):
        item = getattr(log, name)
        if item is not None:
            parts.append(f"{len(item)} {name.replace('_', ' ')}")
    console.print(f"wrote {args.out}: {', '.join(parts)} in {dt:.2f} s "
                  f"({log.obs.n_epochs / dt:.0f} epochs/s; reading {t_read:.2f} s)")


# --------------------------------------------------------------------------- fgo-spp

_SPP_EXAMPLES = """examples:
  fgo-spp berlin.mcap --out out/spp_berlin
  fgo-spp walk.mcap --out out/spp_walk --elevation-mask-deg 15 --systems GE

outputs (in --out):
  trajectory.csv  gps_week, gps_tow_s, lat/lon/h, ECEF, clock per system, satellites used, PDOP
  residuals.csv   per observation: time, satellite, elevation, azimuth, C/N0, LS residual, used
  summary.json    epochs, epochs_solved, epochs_per_s and, with a reference in the log,
                  h_rmse_m, h_p50_m, h_p95_m, h_max_m (horizontal error matched in GPS time)
"""


def build_spp_parser() -> argparse.ArgumentParser:
    p = FgoArgumentParser(prog="fgo-spp", formatter_class=argparse.RawDescriptionHelpFormatter,
                                description="Single-point positioning (iterative WLS) of every epoch of an fgo log.",
                                epilog=_SPP_EXAMPLES)
    p.add_argument("log", type=Path, help="fgo MCAP log (fgo-convert / fgo-sim output)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--elevation-mask-deg", type=float_in(-90.0, 90.0, hi_open=True), default=10.0, metavar="DEG",
                   help="satellites below this elevation are not used (default %(default)s)")
    p.add_argument("--cn0-mask-dbhz", type=float_in(0.0, 100.0), default=0.0, metavar="DBHZ",
                   help="observations below this C/N0 are not used (default %(default)s: none)")
    p.add_argument("--systems", default="GREJC", help="constellation letters to use (default %(default)s)")
    p.add_argument("--no-iono", action="store_true", help="do not apply the Klobuchar ionosphere")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs in --out")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress details (INFO) to stderr")
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    return p


def spp_main(argv: list[str] | None = None) -> int:
    """Entry point of ``fgo-spp``."""
    return cli_main("fgo-spp", build_spp_parser, _spp, argv)


def _spp(args: argparse.Namespace) -> None:
    from rich.console import Console
    from rich.table import Table

    from gnss_io.metrics import error_stats_m, horizontal_errors_m
    from gnss_io.log import SATELLITE_TOPICS, read_log
    from gnss_io.precise import describe_source, orbit_source
    from gnss_io.trajectory_csv import write_trajectory_csv
    from plumbing.products import OutputSet, write_columns_csv, write_json
    from gnss_io.spp import SppConfig, solve_spp
    from gnss_io.types import gps_week_tow

    systems = tuple(args.systems.upper())
    if not systems or set(systems) - set("GREJC"):
        raise InputError(f"--systems: letters from GREJC expected, got {args.systems!r}")
    # Checked now (nothing created), claimed and written as one set at the end (plumbing.products).
    outs = OutputSet(force=args.force)
    out = outs.folder(args.out, ["trajectory.csv", "residuals.csv", "summary.json"])
    console = Console(stderr=True, soft_wrap=True)  # a line stays one line in a pipe or a log file
    t0 = time.perf_counter()
    log = read_log(args.log, topics=("obs", *SATELLITE_TOPICS, "truth"))
    read_s = time.perf_counter() - t0
    config = SppConfig(elevation_mask_deg=args.elevation_mask_deg, cn0_mask_dbhz=args.cn0_mask_dbhz,
                       systems=systems, use_ionosphere=not args.no_iono)
    t1 = time.perf_counter()
    table = orbit_source(log, name=args.log)
    sol = solve_spp(log.obs, table, log.iono, config)
    solve_s = time.perf_counter() - t1
    extra = {f"clk_{s}_m": sol.clk_m[:, j] for j, s in enumerate(sol.systems)}
    extra.update({"n_used": sol.n_used, "pdop": sol.pdop, "vx_ecef_mps": sol.v_ecef_mps[:, 0],
                  "vy_ecef_mps": sol.v_ecef_mps[:, 1], "vz_ecef_mps": sol.v_ecef_mps[:, 2]})
    week, tow = gps_week_tow(log.obs.t_gps_s)
    summary = {"log": str(args.log), "epochs": log.obs.n_epochs, "epochs_solved": int(sol.solved.sum()),
               "epochs_per_s": log.obs.n_epochs / solve_s if solve_s > 0 else float("inf"),
               "solve_s": solve_s, "read_s": read_s, "n_obs": log.obs.n_obs, "n_used": int(sol.used.sum()),
               "systems": list(sol.systems), "orbits": describe_source(table), "config": asdict(config)}
    if log.truth is not None:
        stats = error_stats_m(horizontal_errors_m(sol.t_gps_s, sol.p_ecef_m, log.truth))
        summary.update(asdict(stats))
    with outs.writing():
        write_trajectory_csv(outs.path(out / "trajectory.csv"), sol.t_gps_s, sol.p_ecef_m, extra=extra)
        write_columns_csv(outs.path(out / "residuals.csv"), {
            "gps_week": week, "gps_tow_s": tow, "sat_id": log.obs.sat_id, "signal": log.obs.signal,
            "el_deg": np.rad2deg(sol.el_rad), "az_deg": np.rad2deg(sol.az_rad), "cn0_dbhz": log.obs.cn0_dbhz,
            "residual_m": sol.residual_m, "used": sol.used})
        write_json(outs.path(out / "summary.json"), summary)
    tab = Table(title=f"fgo-spp {args.log.name}")
    tab.add_column("metric")
    tab.add_column("value", justify="right")  # as fgo-run's table
    for k in ("epochs", "epochs_solved", "epochs_per_s", "h_rmse_m", "h_p50_m", "h_p95_m", "h_max_m"):
        if k in summary:
            v = summary[k]
            tab.add_row(k, f"{v:.2f}" if isinstance(v, float) else str(v))
    console.print(tab)
    console.print(f"satellite states: {summary['orbits']}")
    console.print(f"wrote {out}/trajectory.csv, residuals.csv, summary.json")

