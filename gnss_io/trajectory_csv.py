"""The trajectory file every command writes (``trajectory.csv``): GPS week and time of week,
geodetic and ECEF position, then any extra columns (docs/fgo.md, "Outputs")."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import pymap3d
from numpy.typing import NDArray

from gnss_io.types import gps_week_tow
from plumbing.products import write_columns_csv

__all__ = ["write_trajectory_csv"]


def write_trajectory_csv(path: Path, t_gps_s: NDArray, p_ecef_m: NDArray, *, extra: Mapping[str, NDArray] | None = None) -> None:
    """``gps_week,gps_tow_s,lat_deg,lon_deg,h_m,x_ecef_m,y_ecef_m,z_ecef_m[,extra...]``; NaN rows kept empty."""
    week, tow = gps_week_tow(t_gps_s)
    lat, lon, h = pymap3d.ecef2geodetic(p_ecef_m[:, 0], p_ecef_m[:, 1], p_ecef_m[:, 2])
    cols: dict[str, NDArray] = {"gps_week": week, "gps_tow_s": tow, "lat_deg": lat, "lon_deg": lon, "h_m": h,
                                "x_ecef_m": p_ecef_m[:, 0], "y_ecef_m": p_ecef_m[:, 1], "z_ecef_m": p_ecef_m[:, 2]}
    cols.update(extra or {})
    write_columns_csv(path, cols)
