"""Wheel odometry: libRSF ``odom3`` lines -> :class:`~gnss_io.types.OdometrySamples`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gnss_io.errors import InputError
from gnss_io.readers.truth import read_librsf_rows
from gnss_io.types import OdometrySamples, gps_seconds

__all__ = ["read_librsf_odometry"]


def read_librsf_odometry(path: Path, *, time_offset_s: float, gps_week: int) -> OdometrySamples:
    """``odom3 t vx vy vz wx wy wz`` + 6 variances: body velocity (m/s) and turn rates (rad/s).

    Forward speed is ``vx`` and yaw rate ``wz`` (counter-clockwise positive). Relative ``t``:
    GPS time of week = t + ``time_offset_s`` in week ``gps_week``.
    """
    a = read_librsf_rows(Path(path), "odom3")
    if a.shape[1] < 7:
        raise InputError(f"{path}: odom3 lines need t vx vy vz wx wy wz")
    t = np.asarray(gps_seconds(gps_week, a[:, 0] + time_offset_s))
    order = np.argsort(t, kind="stable")
    return OdometrySamples(t[order], a[order, 1], a[order, 6])
