"""IMU logs in CSV -> :class:`~gnss_io.types.ImuSamples` in the FLU body frame.

The column layout is described by :class:`ImuCsvFormat`; the default is the format of
rtklibexplorer's ``imu_*_sf.csv`` (time in GPST seconds since 1970 without leap seconds,
accelerometer in g, gyroscope in rad/s). The mounting is given as roll/pitch/yaw of the IMU
relative to a forward-right-down body (the convention of rtklibexplorer's configs) and is
converted once, here, to our forward-left-up body frame.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plumbing.errors import InputError
from gnss_io.types import GPS_UNIX_OFFSET_S, ImuMounting, ImuSamples

__all__ = ["STANDARD_GRAVITY_MPS2", "ACCEL_MEDIAN_BOUNDS_MPS2", "GYRO_MAX_RADPS", "GPS_WEEK_BOUNDS", "ImuCsvFormat", "read_imu_csv", "rotation_frd_rpy_to_flu", "mounting_from_rpy"]

logger = logging.getLogger(__name__)

STANDARD_GRAVITY_MPS2 = 9.80665
_R_FLU_FRD = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class ImuCsvFormat:
    """Where the numbers sit in an IMU CSV and in which units.

    time_scale: ``unix_gps`` (GPST seconds since 1970-01-01, no leap seconds), ``gps``
    (seconds since 1980-01-06) or ``unix_utc`` (Unix time; needs ``leap_seconds``).
    """

    time_col: int = 0
    accel_cols: tuple[int, int, int] = (1, 2, 3)
    gyro_cols: tuple[int, int, int] = (4, 5, 6)
    time_scale: str = "unix_gps"
    accel_unit: str = "g"      # "g" or "mps2"
    gyro_unit: str = "radps"   # "radps" or "degps"
    delimiter: str = ","
    leap_seconds: int = 18


def rotation_frd_rpy_to_flu(rpy_deg: tuple[float, float, float]) -> np.ndarray:
    """``R_flu_imu`` (3, 3) for an IMU at roll/pitch/yaw (deg, Z-Y-X) relative to an FRD body."""
    r, p, y = np.deg2rad(rpy_deg)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return _R_FLU_FRD @ (rz @ ry @ rx)


def mounting_from_rpy(rpy_deg: tuple[float, float, float], lever_body_m: tuple[float, float, float]) -> ImuMounting:
    R = rotation_frd_rpy_to_flu(rpy_deg)
    return ImuMounting(R_body_imu=tuple(tuple(float(v) for v in row) for row in R),
                       lever_body_m=tuple(float(v) for v in lever_body_m))


#: bounds of a plausible IMU (checked on the whole file, robust statistics):
#: the median specific force of a vehicle or a walker is gravity within a few m/s²
#: (walk_0827: 9.92 m/s²; a car: 9.8 ± 0.5), so a median outside [4, 20] m/s² means a wrong
#: unit (|f| ~ 9.8 read as g gives 96 m/s²; g read as m/s² gives 1.0).
ACCEL_MEDIAN_BOUNDS_MPS2 = (4.0, 20.0)
#: MEMS gyroscopes saturate at 2000 deg/s = 34.9 rad/s; rates above that are deg/s read as rad/s.
GYRO_MAX_RADPS = 35.0
#: sample intervals of an IMU (0.1 ms to 1 s): anything else is a wrong time column or scale.
IMU_DT_BOUNDS_S = (1e-4, 1.0)
#: GPS weeks a recording can carry (1999-08-22 .. 2058): others mean a wrong time scale.
GPS_WEEK_BOUNDS = (1024, 4096)


def read_imu_csv(path: Path, *, fmt: ImuCsvFormat = ImuCsvFormat(),
                 mounting: ImuMounting = ImuMounting()) -> ImuSamples:
    """Read an IMU CSV and rotate it into the body frame with ``mounting.R_body_imu``.

    Validates what it reads (every failure an :class:`InputError` naming the file):
    a last line without its newline (a file cut short), a row with fewer columns, NaN or
    infinite values, times outside GPS weeks 1024-4095 or going backwards, median sample
    intervals outside 0.1 ms-1 s, a median specific force outside 4-20 m/s² (the error
    names ``--imu-accel-unit``) and rotation rates above 35 rad/s (names ``--imu-gyro-unit``).
    Duplicate timestamps are dropped with a warning.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    _check_complete_last_line(path, "IMU CSV")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" becomes our error below
            a = np.loadtxt(path, delimiter=fmt.delimiter, ndmin=2, comments="#")
    except ValueError as err:
        raise InputError(f"{path}: malformed IMU CSV ({' '.join(str(err).split())})") from None
    need = max(fmt.time_col, *fmt.accel_cols, *fmt.gyro_cols) + 1
    if a.shape[0] == 0 or a.shape[1] < need:
        raise InputError(f"{path}: IMU CSV needs at least {need} columns per row")
    if a.shape[0] < 2:
        raise InputError(f"{path}: IMU CSV holds {a.shape[0]} sample; at least 2 are needed")
    used = a[:, sorted({fmt.time_col, *fmt.accel_cols, *fmt.gyro_cols})]
    if not np.isfinite(used).all():
        bad = int(np.flatnonzero(~np.isfinite(used).all(axis=1))[0])
        raise InputError(f"{path}: IMU CSV has NaN or infinite values (first in data row {bad + 1})")
    t = a[:, fmt.time_col]
    if fmt.time_scale == "unix_gps":
        t = t - GPS_UNIX_OFFSET_S
    elif fmt.time_scale == "unix_utc":
        t = t - GPS_UNIX_OFFSET_S + fmt.leap_seconds
    elif fmt.time_scale != "gps":
        raise InputError(f"unknown IMU time scale {fmt.time_scale!r}")
    _check_gps_times(path, t, "IMU")
    dt = np.diff(t)
    if np.any(dt < 0):
        i = int(np.flatnonzero(dt < 0)[0])
        raise InputError(f"{path}: IMU times go backwards at data row {i + 2} ({dt[i]:.6f} s)")
    dt_median = float(np.median(dt))
    if not IMU_DT_BOUNDS_S[0] <= dt_median <= IMU_DT_BOUNDS_S[1]:
        raise InputError(f"{path}: median IMU sample interval {dt_median:g} s is outside "
                         f"{IMU_DT_BOUNDS_S[0]:g}-{IMU_DT_BOUNDS_S[1]:g} s (wrong time column or --imu-time?)")
    acc = a[:, list(fmt.accel_cols)] * (STANDARD_GRAVITY_MPS2 if fmt.accel_unit == "g" else 1.0)
    gyr = a[:, list(fmt.gyro_cols)] * (np.pi / 180.0 if fmt.gyro_unit == "degps" else 1.0)
    _check_magnitudes(path, acc, gyr, fmt)
    R = np.asarray(mounting.R_body_imu, dtype=np.float64)
    order = np.arange(len(t))
    if np.any(dt == 0):
        logger.warning("%s: %d duplicate IMU timestamps dropped", path.name, int(np.sum(dt == 0)))
        order = order[np.concatenate([[True], dt > 0])]
    return ImuSamples(t[order], acc[order] @ R.T, gyr[order] @ R.T)


def _check_complete_last_line(path: Path, what: str) -> None:
    """InputError when the file's last line lacks its newline: a line-oriented log cut short
    (every writer of these formats ends its lines; a cut number would be read as data)."""
    size = path.stat().st_size
    if size == 0:
        raise InputError(f"{path}: empty {what}")
    with open(path, "rb") as f:
        f.seek(size - 1)
        last = f.read(1)
    if last not in (b"\n", b"\r"):
        raise InputError(f"{path}: {what} ends inside a line (file cut short after {size} bytes?)")


def _check_gps_times(path: Path, t_gps_s: np.ndarray, what: str) -> None:
    week = np.floor(np.asarray(t_gps_s) / 604800.0)
    lo, hi = GPS_WEEK_BOUNDS
    if week.min() < lo or week.max() >= hi:
        raise InputError(f"{path}: {what} times fall in GPS weeks {week.min():.0f}-{week.max():.0f}, "
                         f"outside {lo}-{hi - 1} (wrong time scale or offset?)")


def _check_magnitudes(path: Path, acc_mps2: np.ndarray, gyr_radps: np.ndarray, fmt: ImuCsvFormat) -> None:
    f_median = float(np.median(np.linalg.norm(acc_mps2, axis=1)))
    lo, hi = ACCEL_MEDIAN_BOUNDS_MPS2
    if not lo <= f_median <= hi:
        if fmt.accel_unit == "g" and lo <= f_median / STANDARD_GRAVITY_MPS2 <= hi:
            hint = "the file looks like m/s²: use --imu-accel-unit mps2"
        elif fmt.accel_unit == "mps2" and lo <= f_median * STANDARD_GRAVITY_MPS2 <= hi:
            hint = "the file looks like g: use --imu-accel-unit g"
        else:
            hint = "check --imu-columns and --imu-accel-unit (g or mps2)"
        raise InputError(f"{path}: median specific force {f_median:.2f} m/s² (accel read as {fmt.accel_unit}) is not "
                         f"gravity ({lo:g}-{hi:g} m/s²); {hint}")
    w_max = float(np.percentile(np.linalg.norm(gyr_radps, axis=1), 99))
    if w_max > GYRO_MAX_RADPS:
        hint = ("the file looks like deg/s: use --imu-gyro-unit degps" if fmt.gyro_unit == "radps"
                else "check --imu-columns and --imu-gyro-unit (radps or degps)")
        raise InputError(f"{path}: rotation rates up to {w_max:.1f} rad/s (gyro read as {fmt.gyro_unit}) exceed "
                         f"{GYRO_MAX_RADPS:g} rad/s, the range of a MEMS gyroscope; {hint}")
