"""Assemble a :class:`~gnss_io.types.GnssLog` from receiver files (what ``fgo-convert`` does).

Each ``from_*`` function reads one family of receiver output plus the optional side files
(truth, IMU, odometry) and returns the log in memory; :func:`gnss_io.log.write_log` writes it.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from plumbing.errors import InputError
from gnss_io.readers.imu import ImuCsvFormat, mounting_from_rpy, read_imu_csv
from gnss_io.readers.odometry import read_librsf_odometry
from gnss_io.readers.rinex_nav import read_rinex_nav
from gnss_io.readers.rinex_obs import read_rinex_obs
from gnss_io.readers.smartloc import read_smartloc
from gnss_io.readers.truth import TruthColumns, TruthFormat, read_truth, static_truth
from gnss_io.types import GlonassEphemeris, GnssLog, ImuMounting, KlobucharParams, LogInfo, gps_week_tow

__all__ = ["SideInputs", "attach_precise", "from_rinex", "from_ubx", "from_smartloc", "from_android", "from_rosbag", "glonass_slots"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SideInputs:
    """Optional files next to the GNSS observations.

    truth_time_offset_s / odometry_time_offset_s: for libRSF files with relative time
    (GPS time of week = t + offset, in the week of the first observation epoch).
    truth_height_offset_m: added to reference heights given above sea level (geoid undulation).
    truth_format / truth_columns: the reference file's format (``auto`` detects it) or its explicit
    column layout (see :func:`gnss_io.readers.truth.read_truth`).
    truth_static_llh: a surveyed point (lat deg, lon deg, h m above the ellipsoid) used as the
    reference at every observation epoch (static receiver), instead of a ``truth`` file.
    imu_rpy_deg: IMU roll/pitch/yaw relative to a forward-right-down body; lever_body_m:
    antenna relative to the IMU in the (forward-left-up) body frame.
    sp3 / clk: precise orbit (SP3) and clock (RINEX clock) files, stored in the log as the
    satellite source (see :mod:`gnss_io.precise`); with ``sp3`` navigation files are optional.
    """

    truth: Path | None = None
    truth_time_offset_s: float = 0.0
    truth_height_offset_m: float = 0.0
    truth_format: TruthFormat = TruthFormat.AUTO
    truth_columns: TruthColumns | None = None
    truth_static_llh: tuple[float, float, float] | None = None
    imu: Path | None = None
    imu_format: ImuCsvFormat = ImuCsvFormat()
    imu_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lever_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    odometry: Path | None = None
    odometry_time_offset_s: float | None = None
    sp3: tuple[Path, ...] = ()
    clk: tuple[Path, ...] = ()


def glonass_slots(ephemerides) -> dict[str, int]:
    """GLONASS FDMA channel per satellite id from the navigation records."""
    return {e.sat_id: e.freq_slot for e in ephemerides if isinstance(e, GlonassEphemeris)}


def from_rinex(obs_path: Path, nav_paths: Sequence[Path], side: SideInputs = SideInputs(), *,
               accept_truncated: bool = False) -> GnssLog:
    """RINEX observation file + navigation files (+ side inputs) -> log.

    ``accept_truncated``: observation or navigation files cut short keep their complete epochs /
    records (one warning each) instead of being refused.

    With precise orbits (``side.sp3``) the navigation files are optional: they then serve the
    ionosphere model, the GLONASS channels, the group delays and the satellites the SP3 lacks.
    """
    if not nav_paths and not side.sp3:
        raise InputError("at least one RINEX navigation file is needed (or precise orbits: --sp3)")
    ephemerides, iono = (read_rinex_nav(list(nav_paths), accept_truncated=accept_truncated) if nav_paths
                         else ([], None))
    obs = read_rinex_obs(obs_path, glonass_slots=glonass_slots(ephemerides), accept_truncated=accept_truncated)
    info = LogInfo(source="rinex", source_files=tuple(str(Path(p).name) for p in [obs_path, *nav_paths]),
                   receiver=_rinex_receiver(obs_path), leap_seconds=-1)
    log = GnssLog(obs=obs, ephemerides=tuple(ephemerides), iono=iono, info=info)
    return _attach_side(log, side)


def from_ubx(ubx_path: Path, nav_paths: Sequence[Path] = (), side: SideInputs = SideInputs(), *,
             accept_truncated: bool = False, progress: bool = True) -> GnssLog:
    """u-blox UBX stream (observations and broadcast subframes) (+ extra nav files) -> log.

    ``accept_truncated``: use the complete messages of a stream cut mid-frame (with a warning)
    instead of refusing it (see :func:`gnss_io.readers.ubx.read_ubx`). ``progress``: a bar over
    the file's bytes, on a terminal only."""
    from gnss_io.readers.ubx import read_ubx

    # No bar into a pipe or a log file (a failing run would leave its remains in the error output).
    ubx = read_ubx(ubx_path, progress=progress and sys.stderr.isatty(), accept_truncated=accept_truncated)
    ephemerides, iono = _with_nav_files(ubx_path, "stream", ubx.ephemerides, ubx.iono, nav_paths, side,
                                        accept_truncated)
    info = LogInfo(source="ubx", source_files=tuple(str(Path(p).name) for p in [ubx_path, *nav_paths]),
                   receiver=ubx.receiver, leap_seconds=ubx.leap_seconds)
    log = GnssLog(obs=ubx.obs, ephemerides=ephemerides, iono=iono, info=info)
    return _attach_side(log, side)


def _with_nav_files(path: Path, what: str, ephemerides, iono: KlobucharParams | None, nav_paths: Sequence[Path],
                    side: SideInputs, accept_truncated: bool) -> tuple[tuple, KlobucharParams | None]:
    """A recording's own broadcast records (and ionosphere) plus those of extra RINEX navigation
    files; none at all (and no precise orbits) is an InputError."""
    ephemerides = list(ephemerides)
    if nav_paths:
        extra, extra_iono = read_rinex_nav(list(nav_paths), accept_truncated=accept_truncated)
        ephemerides += list(extra)
        iono = iono or extra_iono
    if not ephemerides and not side.sp3:
        raise InputError(f"{path}: no broadcast ephemerides in the {what}; pass --nav files (or --sp3)")
    return tuple(ephemerides), iono


def from_smartloc(csv_path: Path, nav_paths: Sequence[Path], side: SideInputs = SideInputs(), *,
                  accept_truncated: bool = False) -> GnssLog:
    """smartLoc RXM-RAWX table (observations, NLOS labels, reference) + navigation files -> log.

    ``accept_truncated``: navigation files cut short keep their complete records (one warning)."""
    if not nav_paths and not side.sp3:
        raise InputError("at least one navigation file (--nav) is needed (or precise orbits: --sp3)")
    contents = read_smartloc(csv_path)
    ephemerides, iono = (read_rinex_nav(list(nav_paths), accept_truncated=accept_truncated) if nav_paths
                         else ([], None))
    info = LogInfo(source="smartloc", source_files=tuple(str(Path(p).name) for p in [csv_path, *nav_paths]),
                   receiver="u-blox (smartLoc)", leap_seconds=contents.leap_seconds)
    log = GnssLog(obs=contents.obs, ephemerides=tuple(ephemerides), iono=iono, truth=contents.truth,
                  labels=contents.labels, info=info)
    return _attach_side(log, side)


def from_android(txt_path: Path, nav_paths: Sequence[Path] = (), side: SideInputs = SideInputs(), *,
                 gsdc_satellites: Path | None = None, accept_truncated: bool = False) -> GnssLog:
    """Android GnssLogger text log (``Raw`` rows) + a satellite source (+ side inputs) -> log.

    Pseudoranges are formed from the receiver and satellite times
    (:func:`gnss_io.readers.android.read_android_raw`). Satellites come from RINEX navigation
    files (``nav_paths``), precise orbits (``side.sp3``) or a Smartphone Decimeter Challenge
    ``device_gnss.csv`` (``gsdc_satellites``: the organisers' satellite states, stored as precise
    orbits, with their ionosphere and inter-signal bias in the band-1 clocks, see
    :func:`gnss_io.readers.android.read_gsdc_satellites`). A Decimeter Challenge
    ``ground_truth.csv`` or the phone's NMEA file as ``side.truth`` is read by
    :func:`gnss_io.readers.android.read_android_truth`, other references by ``read_truth``.
    ``accept_truncated``: a log or navigation file cut short keeps its complete rows/records."""
    from gnss_io.readers.android import (is_android_truth, read_android_raw, read_android_truth,
                                         read_gsdc_satellites)

    if gsdc_satellites is not None and (nav_paths or side.sp3):
        raise InputError("--gsdc-satellites is a complete satellite source (its clocks hold the organisers' "
                         "ionosphere): give it without --nav/--sp3")
    if gsdc_satellites is None and not nav_paths and not side.sp3:
        raise InputError("Android logs need satellite orbits: give --nav RINEX navigation file(s), --sp3, "
                         "or --gsdc-satellites device_gnss.csv")
    ephemerides, iono = (read_rinex_nav(list(nav_paths), accept_truncated=accept_truncated) if nav_paths
                         else ([], None))
    raw = read_android_raw(txt_path, accept_truncated=accept_truncated)
    files = [txt_path, *nav_paths] + ([gsdc_satellites] if gsdc_satellites is not None else [])
    info = LogInfo(source="android", source_files=tuple(str(Path(p).name) for p in files),
                   receiver=raw.receiver or "Android (GnssLogger)", leap_seconds=raw.leap_seconds)
    orbits = (read_gsdc_satellites(gsdc_satellites, raw.obs, leap_seconds=raw.leap_seconds)
              if gsdc_satellites is not None else None)
    if orbits is not None:
        # Readers of the log must know these clocks are band-1 specific and hold the ionosphere.
        info = replace(info, extra={**dict(info.extra), "satellite_source": "gsdc"})
    log = GnssLog(obs=raw.obs, ephemerides=tuple(ephemerides), iono=iono, info=info, precise_orbits=orbits)
    phone_truth = side.truth is not None and side.truth_format == TruthFormat.AUTO and is_android_truth(side.truth)
    if not phone_truth:
        return _attach_side(log, side)
    if side.truth_static_llh is not None:
        raise InputError("--truth and --truth-static: give one reference, not both")
    if side.truth_time_offset_s:
        raise InputError(f"{side.truth}: --truth-time-offset is for relative-time references; this one has UTC times")
    log = _attach_side(log, replace(side, truth=None))
    truth = read_android_truth(side.truth, leap_seconds=raw.leap_seconds,
                               height_offset_m=side.truth_height_offset_m)
    _check_overlap(log, truth.t_gps_s, side.truth, "reference")
    extra = dict(log.info.extra)
    extra.setdefault("truth_point", "antenna")
    return replace(log, truth=truth, info=replace(log.info, source_files=log.info.source_files
                                                  + (Path(side.truth).name,), extra=extra))


def from_rosbag(bag_path: Path, nav_paths: Sequence[Path] = (), side: SideInputs = SideInputs(), *,
                topics: dict[str, str] | None = None, accept_truncated: bool = False) -> GnssLog:
    """ROS 1 / ROS 2 bag (u-blox RxmRAWX/RxmSFRBX or gnss_comm messages, Imu, NavSatFix) -> log.

    Topics by message type, ``topics`` overrides (see :mod:`gnss_io.readers.rosbag`). The bag's
    Imu messages are mounted with ``side.imu_rpy_deg``/``side.lever_body_m`` and its NavSatFix
    fixes are the reference, unless ``side`` gives an IMU CSV or a reference file/point, which
    replace them. ``accept_truncated``: ``nav_paths`` cut short keep their complete records."""
    from gnss_io.readers.rosbag import read_rosbag

    mounting = mounting_from_rpy(side.imu_rpy_deg, side.lever_body_m)
    bag = read_rosbag(bag_path, topics=topics, mounting=mounting)
    ephemerides, iono = _with_nav_files(bag_path, "bag", bag.ephemerides, bag.iono, nav_paths, side, accept_truncated)
    extra_info = {"rosbag_topics": ",".join(f"{k}={v}" for k, v in sorted(bag.topics.items()))}
    info = LogInfo(source="rosbag", source_files=tuple(str(Path(p).name) for p in [bag_path, *nav_paths]),
                   receiver=bag.receiver, leap_seconds=bag.leap_seconds, extra=extra_info)
    log = GnssLog(obs=bag.obs, ephemerides=ephemerides, iono=iono, info=info)
    if bag.imu is not None and side.imu is None:
        _check_overlap(log, bag.imu.t_gps_s, bag_path, "IMU")
        # the mounting (rotation and lever) is the bag IMU's; _attach_side must not replace it
        log = replace(log, imu=bag.imu, info=replace(info, mounting=mounting))
        side = replace(side, lever_body_m=(0.0, 0.0, 0.0))
    if bag.truth is not None and side.truth is None and side.truth_static_llh is None:
        _check_overlap(log, bag.truth.t_gps_s, bag_path, "reference")
        log = replace(log, truth=bag.truth)
    return _attach_side(log, side)


def attach_precise(log: GnssLog, side: SideInputs) -> GnssLog:
    """Precise orbits/clocks of ``side`` cropped to the observations (what interpolation needs)."""
    if not side.sp3:
        if side.clk:
            raise InputError("--clk needs --sp3: a clock file gives clocks, the orbits come from SP3")
        return log
    from gnss_io.readers.clk import crop_clocks, read_clk_files
    from gnss_io.readers.sp3 import crop_sp3, read_sp3_files

    t0, t1 = float(log.obs.epoch_t_gps_s[0]), float(log.obs.epoch_t_gps_s[-1])
    orbits = read_sp3_files(side.sp3)
    names = ", ".join(Path(p).name for p in side.sp3)
    _check_product_overlap(log, orbits.t_gps_s, names, "precise orbit")
    if orbits.t_gps_s[0] > t0 or orbits.t_gps_s[-1] < t1:
        logger.warning("%s: precise orbits cover only part of the observations (GPS TOW %.0f-%.0f); "
                       "epochs outside use broadcast records where the log has them", names,
                       gps_week_tow(float(orbits.t_gps_s[0]))[1], gps_week_tow(float(orbits.t_gps_s[-1]))[1])
    orbits = crop_sp3(orbits, t0, t1)
    clocks = None
    if side.clk:
        clocks = read_clk_files(side.clk)
        clk_names = ", ".join(Path(p).name for p in side.clk)
        _check_product_overlap(log, clocks.t_gps_s, clk_names, "precise clock")
        clocks = crop_clocks(clocks, t0, t1)
    if log.iono is None:
        logger.warning("no broadcast ionosphere parameters (no navigation file with them): the log has no "
                       "ionosphere model, single-frequency positions carry the full ionospheric delay")
    if not log.ephemerides:
        logger.warning("no broadcast records: group delays (TGD/BGD) are not applied to the precise clocks "
                       "(up to ~2 m of range for GPS)")
        if np.any(log.obs.system == "R") and not np.all(np.isfinite(log.obs.freq_hz[log.obs.system == "R"])):
            logger.warning("no GLONASS channel numbers (they come with GLONASS navigation records): "
                           "GLONASS carrier frequencies unknown, so their Doppler is not used")
    files = log.info.source_files + tuple(Path(p).name for p in (*side.sp3, *side.clk))
    logger.info("precise orbits: %d epochs x %d satellites%s", len(orbits), orbits.sat_id.size,
                f"; clocks: {len(clocks)} epochs x {clocks.sat_id.size} satellites" if clocks is not None else "")
    return replace(log, precise_orbits=orbits, precise_clocks=clocks,
                   info=replace(log.info, source_files=files))


def _check_product_overlap(log: GnssLog, t: np.ndarray, names: str, what: str) -> None:
    t0, t1 = float(log.obs.epoch_t_gps_s[0]), float(log.obs.epoch_t_gps_s[-1])
    if len(t) == 0 or t[-1] < t0 or t[0] > t1:
        w0, s0 = gps_week_tow(t0)
        raise InputError(f"{names}: {what} times (GPS week {int(gps_week_tow(float(t[0]))[0])} TOW "
                         f"{gps_week_tow(float(t[0]))[1]:.0f}-{gps_week_tow(float(t[-1]))[1]:.0f}) do not overlap "
                         f"the observations (week {int(w0)} TOW {float(s0):.0f}-{gps_week_tow(t1)[1]:.0f}): "
                         "give the product of the observation day")


def _check_broadcast_coverage(log: GnssLog, names: str) -> None:
    """Refuse navigation files that serve no epoch: observations and navigation of different
    days convert to a log in which nothing can be solved. Warn when most epochs go unsolved.

    An epoch counts as served when at least four of its satellites have a healthy broadcast
    record within the record's validity (:func:`gnss_io.orbits.select_ephemeris`)."""
    from gnss_io.orbits import EphemerisTable, select_ephemeris

    obs = log.obs
    epoch = np.repeat(np.arange(obs.n_epochs), np.diff(obs.epoch_start))
    sel = select_ephemeris(EphemerisTable.from_records(log.ephemerides), obs.sat_id, obs.epoch_t_gps_s[epoch])
    _, sat_code = np.unique(obs.sat_id, return_inverse=True)
    pairs = np.unique(epoch[sel.valid] * (int(sat_code.max()) + 1) + sat_code[sel.valid])
    n_sat = np.bincount(pairs // (int(sat_code.max()) + 1), minlength=obs.n_epochs)
    served = int(np.sum(n_sat >= 4))
    if served == 0:
        toe = np.array([e.toe_gps_s for e in log.ephemerides])
        w, s0 = gps_week_tow(float(obs.epoch_t_gps_s[0]))
        raise InputError(f"{names}: the navigation records (toe GPS week {int(gps_week_tow(float(toe.min()))[0])} "
                         f"TOW {gps_week_tow(float(toe.min()))[1]:.0f}-{gps_week_tow(float(toe.max()))[1]:.0f}) "
                         f"serve no observation epoch (week {int(w)} TOW {float(s0):.0f}-"
                         f"{gps_week_tow(float(obs.epoch_t_gps_s[-1]))[1]:.0f}) with 4 satellites: "
                         "give the navigation files of the observation day")
    if served < 0.5 * obs.n_epochs:
        logger.warning("%s: only %d of %d epochs have 4 or more satellites with a broadcast record; "
                       "the others cannot be solved (navigation files of another time, or incomplete?)",
                       names, served, obs.n_epochs)


def _attach_side(log: GnssLog, side: SideInputs) -> GnssLog:
    log = attach_precise(log, side)
    if log.precise_orbits is None and log.ephemerides:
        _check_broadcast_coverage(log, ", ".join(log.info.source_files[1:]) or "navigation records")
    week = int(gps_week_tow(float(log.obs.epoch_t_gps_s[0]))[0])
    truth = log.truth
    if side.truth is not None:
        if side.truth_static_llh is not None:
            raise InputError("--truth and --truth-static: give one reference, not both")
        truth = read_truth(side.truth, time_offset_s=side.truth_time_offset_s, gps_week=week,
                           height_offset_m=side.truth_height_offset_m, fmt=side.truth_format,
                           columns=side.truth_columns)
        _check_overlap(log, truth.t_gps_s, side.truth, "reference")
    elif side.truth_static_llh is not None:
        truth = static_truth(*side.truth_static_llh, log.obs.epoch_t_gps_s)
    odometry = log.odometry
    if side.odometry is not None:
        offset = side.truth_time_offset_s if side.odometry_time_offset_s is None else side.odometry_time_offset_s
        odometry = read_librsf_odometry(side.odometry, time_offset_s=offset, gps_week=week)
        _check_overlap(log, odometry.t_gps_s, side.odometry, "odometry")
    imu, mounting = log.imu, log.info.mounting
    if side.imu is not None:
        mounting = mounting_from_rpy(side.imu_rpy_deg, side.lever_body_m)
        imu = read_imu_csv(side.imu, fmt=side.imu_format, mounting=mounting)
        _check_overlap(log, imu.t_gps_s, side.imu, "IMU")
    elif side.lever_body_m != (0.0, 0.0, 0.0):
        mounting = ImuMounting(lever_body_m=side.lever_body_m)
    files = log.info.source_files + tuple(str(Path(p).name) for p in (side.truth, side.imu, side.odometry) if p)
    extra = dict(log.info.extra)
    if truth is not None:
        # Receiver-side references (RTK of the same antenna, smartLoc's reference receiver,
        # libRSF's ground truth) describe an antenna, not the IMU; say so for evaluation.
        extra.setdefault("truth_point", "antenna")
    if side.truth_static_llh is not None:
        # The reference is a surveyed point, not a file: record it where the file name would be.
        extra["truth_static_llh"] = ",".join(f"{v:.9f}" for v in side.truth_static_llh)
    return replace(log, truth=truth, odometry=odometry, imu=imu,
                   info=replace(log.info, mounting=mounting, source_files=files, extra=extra))


def _check_overlap(log: GnssLog, t: np.ndarray, path: Path, what: str) -> None:
    t0, t1 = float(log.obs.epoch_t_gps_s[0]), float(log.obs.epoch_t_gps_s[-1])
    if len(t) == 0 or t[-1] < t0 - 1.0 or t[0] > t1 + 1.0:
        raise InputError(f"{path}: {what} times do not overlap the observations "
                         f"(GPS TOW {gps_week_tow(t0)[1]:.1f}–{gps_week_tow(t1)[1]:.1f}); check the time offset")


def _rinex_receiver(path: Path) -> str:
    try:
        with open(path, "r", errors="replace") as f:
            for line in f:
                if "REC # / TYPE / VERS" in line:
                    return " ".join(line[20:60].split())
                if "END OF HEADER" in line:
                    break
    except OSError:
        pass
    return ""
