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

from gnss_io.errors import InputError
from gnss_io.types import GPS_UNIX_OFFSET_S, ImuMounting, ImuSamples

__all__ = ["STANDARD_GRAVITY_MPS2", "ImuCsvFormat", "read_imu_csv", "rotation_frd_rpy_to_flu", "mounting_from_rpy"]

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


def read_imu_csv(path: Path, *, fmt: ImuCsvFormat = ImuCsvFormat(),
                 mounting: ImuMounting = ImuMounting()) -> ImuSamples:
    """Read an IMU CSV and rotate it into the body frame with ``mounting.R_body_imu``."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data" becomes our error below
            a = np.loadtxt(path, delimiter=fmt.delimiter, ndmin=2, comments="#")
    except ValueError as err:
        raise InputError(f"{path}: malformed IMU CSV ({err})") from None
    need = max(fmt.time_col, *fmt.accel_cols, *fmt.gyro_cols) + 1
    if a.shape[0] == 0 or a.shape[1] < need:
        raise InputError(f"{path}: IMU CSV needs at least {need} columns per row")
    if not np.isfinite(a[:, : need]).all():
        raise InputError(f"{path}: IMU CSV has NaN or infinite values")
    t = a[:, fmt.time_col]
    if fmt.time_scale == "unix_gps":
        t = t - GPS_UNIX_OFFSET_S
    elif fmt.time_scale == "unix_utc":
        t = t - GPS_UNIX_OFFSET_S + fmt.leap_seconds
    elif fmt.time_scale != "gps":
        raise InputError(f"unknown IMU time scale {fmt.time_scale!r}")
    acc = a[:, list(fmt.accel_cols)] * (STANDARD_GRAVITY_MPS2 if fmt.accel_unit == "g" else 1.0)
    gyr = a[:, list(fmt.gyro_cols)] * (np.pi / 180.0 if fmt.gyro_unit == "degps" else 1.0)
    R = np.asarray(mounting.R_body_imu, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    if np.any(np.diff(t[order]) <= 0):
        logger.warning("%s: %d duplicate IMU timestamps dropped", path.name, int(np.sum(np.diff(t[order]) <= 0)))
        keep = np.concatenate([[True], np.diff(t[order]) > 0])
        order = order[keep]
    return ImuSamples(t[order], acc[order] @ R.T, gyr[order] @ R.T)
