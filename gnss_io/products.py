"""Result files shared by the commands: trajectory CSV, per-observation CSV, summary JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pymap3d
from numpy.typing import NDArray

from gnss_io.types import gps_week_tow

__all__ = ["write_trajectory_csv", "write_columns_csv", "write_json"]


def write_trajectory_csv(path: Path, t_gps_s: NDArray, p_ecef_m: NDArray, *, extra: Mapping[str, NDArray] | None = None) -> None:
    """``gps_week,gps_tow_s,lat_deg,lon_deg,h_m,x_ecef_m,y_ecef_m,z_ecef_m[,extra...]``; NaN rows kept empty."""
    week, tow = gps_week_tow(t_gps_s)
    lat, lon, h = pymap3d.ecef2geodetic(p_ecef_m[:, 0], p_ecef_m[:, 1], p_ecef_m[:, 2])
    cols: dict[str, NDArray] = {"gps_week": week, "gps_tow_s": tow, "lat_deg": lat, "lon_deg": lon, "h_m": h,
                                "x_ecef_m": p_ecef_m[:, 0], "y_ecef_m": p_ecef_m[:, 1], "z_ecef_m": p_ecef_m[:, 2]}
    cols.update(extra or {})
    write_columns_csv(path, cols)


def write_columns_csv(path: Path, columns: Mapping[str, NDArray]) -> None:
    """Write equal-length columns as CSV; floats with enough digits for millimetres in ECEF."""
    names = list(columns)
    arrays = [np.asarray(columns[k]) for k in names]
    n = len(arrays[0]) if arrays else 0
    fmt_cols = []
    for a in arrays:
        if a.dtype.kind in "iub":
            fmt_cols.append(a.astype(np.int64).astype(str))
        elif a.dtype.kind == "f":
            s = np.char.mod("%.10g", a)
            s = np.where(np.abs(a) > 1e5, np.char.mod("%.4f", a), s)
            fmt_cols.append(np.where(np.isfinite(a), s, ""))
        else:
            fmt_cols.append(a.astype(str))
    with open(path, "w") as f:
        f.write(",".join(names) + "\n")
        if n:
            f.write("\n".join(",".join(row) for row in zip(*fmt_cols)) + "\n")


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """JSON with NaN written as null (strict JSON readers reject NaN)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float | np.floating):
            return None if not math.isfinite(float(v)) else float(v)
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.bool_):
            return bool(v)
        if isinstance(v, Mapping):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v
    Path(path).write_text(json.dumps(clean(dict(data)), indent=2) + "\n")
