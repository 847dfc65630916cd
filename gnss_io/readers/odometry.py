"""Wheel odometry: libRSF ``odom3`` lines -> :class:`~gnss_io.types.OdometrySamples`.

What is read is validated (each failure an :class:`~plumbing.errors.InputError` naming the
file and line): the file must end with a complete line (libRSF writers end every line, so a
missing newline is a file cut short, whose last number would otherwise become data), every
``odom3`` line must hold the same number of numeric fields (t, 6 values, 6 variances: 13 in
libRSF), values must be finite and plausible for a wheeled vehicle (|speed| < 100 m/s,
|turn rate| < 10 rad/s), times must not go backwards and must fall in GPS weeks 1024-4095.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from plumbing.errors import InputError
from gnss_io.readers.imu import GPS_WEEK_BOUNDS, _check_complete_last_line
from gnss_io.types import OdometrySamples, gps_seconds

__all__ = ["read_librsf_odometry", "MAX_SPEED_MPS", "MAX_TURN_RATE_RADPS"]

#: a road vehicle's odometry above these is a unit or column error (360 km/h; ~570 deg/s)
MAX_SPEED_MPS = 100.0
MAX_TURN_RATE_RADPS = 10.0


def _odom3_rows(path: Path) -> np.ndarray:
    """Numeric fields of the ``odom3`` lines, (M, K); InputError for ragged or non-numeric lines."""
    rows: list[list[str]] = []
    line_nos: list[int] = []
    with open(path, "r", errors="replace") as f:
        for line_no, line in enumerate(f, start=1):
            if line.startswith("odom3 "):
                rows.append(line.split()[1:])
                line_nos.append(line_no)
    if not rows:
        raise InputError(f"{path}: no 'odom3' lines (not a libRSF odometry file)")
    widths = np.array([len(r) for r in rows])
    width = int(np.bincount(widths).argmax())
    if width < 7:
        raise InputError(f"{path}: odom3 lines need t vx vy vz wx wy wz, found {width} fields")
    bad = np.flatnonzero(widths != width)
    if bad.size:
        raise InputError(f"{path}:{line_nos[int(bad[0])]}: odom3 line has {widths[bad[0]]} fields, "
                         f"the others {width}")
    try:
        return np.array(rows, dtype=np.float64)
    except ValueError:
        for i, r in enumerate(rows):  # only on failure: find the line to name
            try:
                [float(x) for x in r]
            except ValueError:
                raise InputError(f"{path}:{line_nos[i]}: malformed odom3 line") from None
        raise  # pragma: no cover - np.array failed although every field parses


def read_librsf_odometry(path: Path, *, time_offset_s: float, gps_week: int) -> OdometrySamples:
    """``odom3 t vx vy vz wx wy wz`` + 6 variances: body velocity (m/s) and turn rates (rad/s).

    Forward speed is ``vx`` and yaw rate ``wz`` (counter-clockwise positive). Relative ``t``:
    GPS time of week = t + ``time_offset_s`` in week ``gps_week``.

    Returns
    -------
    OdometrySamples with times (M,) in GPS seconds, speed (M,) m/s and yaw rate (M,) rad/s.

    Raises
    ------
    InputError : missing, truncated, ragged, non-numeric or implausible file (module docstring).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    _check_complete_last_line(path, "libRSF file")
    a = _odom3_rows(path)
    if not np.isfinite(a[:, :7]).all():
        raise InputError(f"{path}: odom3 lines hold NaN or infinite values")
    if np.any(np.abs(a[:, 1]) > MAX_SPEED_MPS):
        raise InputError(f"{path}: odometry speed up to {np.abs(a[:, 1]).max():.1f} m/s exceeds {MAX_SPEED_MPS:g} m/s "
                         "(not m/s?)")
    if np.any(np.abs(a[:, 4:7]) > MAX_TURN_RATE_RADPS):
        raise InputError(f"{path}: odometry turn rates up to {np.abs(a[:, 4:7]).max():.1f} rad/s exceed "
                         f"{MAX_TURN_RATE_RADPS:g} rad/s (deg/s?)")
    dt = np.diff(a[:, 0])
    if np.any(dt < 0):
        raise InputError(f"{path}: odometry times go backwards at odom3 line {int(np.flatnonzero(dt < 0)[0]) + 2}")
    t = np.asarray(gps_seconds(gps_week, a[:, 0] + time_offset_s), dtype=np.float64)
    week = np.floor(t / 604800.0)
    if week.min() < GPS_WEEK_BOUNDS[0] or week.max() >= GPS_WEEK_BOUNDS[1]:
        raise InputError(f"{path}: odometry times fall in GPS weeks {week.min():.0f}-{week.max():.0f} "
                         f"(check --odometry-time-offset)")
    return OdometrySamples(t, a[:, 1].copy(), a[:, 6].copy())
