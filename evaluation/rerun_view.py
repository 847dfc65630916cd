"""Rerun logging of one ``fgo-run``: trajectories (map and ENU), reference, sky plot, residuals, errors.

Entity tree (timeline ``gps_time``, a duration since the log's first epoch):

- ``map/fgo``, ``map/reference`` — GeoPoints of the current position, GeoLineStrings (static)
  of the whole path;
- ``enu/fgo``, ``enu/reference`` — the same in ENU metres at the run's navigation origin;
- ``sky/satellites`` — per epoch, satellites at (x, y) = (90° − el)·(sin az, cos az) (north
  up), green used, red excluded by the gate; ``sky/grid`` static elevation rings;
- ``residuals/<sat>`` — post-fit pseudorange residual per satellite (m);
- ``p_nlos/<sat>`` — the gate's p(NLOS) per satellite (learned gates and oracle; absent
  where the gate gives none);
- ``error/horizontal_m`` — horizontal error against the reference (m).

Everything is sent column-wise (``rr.send_columns``), so a 10-minute 10 Hz run logs in well
under a second.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import numpy as np
import pymap3d
from numpy.typing import NDArray

from plumbing.errors import FgoError

__all__ = ["log_run", "blueprint", "time_column", "lat_lon_deg", "enu_m"]

logger = logging.getLogger(__name__)

_GREEN = np.array([40, 200, 80], dtype=np.uint8)
_RED = np.array([230, 50, 50], dtype=np.uint8)


def time_column(rr, t_rel_s: NDArray) -> list:
    """The ``gps_time`` timeline (seconds after the first epoch) as a Rerun index column."""
    return [rr.TimeColumn("gps_time", duration=np.asarray(t_rel_s, dtype=np.float64))]


def lat_lon_deg(p_ecef_m: NDArray) -> NDArray[np.float64]:
    """(N, 3) ECEF metres -> (N, 2) latitude/longitude in degrees for ``rr.GeoPoints``."""
    lat, lon, _ = pymap3d.ecef2geodetic(p_ecef_m[:, 0], p_ecef_m[:, 1], p_ecef_m[:, 2])
    return np.column_stack([lat, lon])


def enu_m(p_ecef_m: NDArray, origin_lla: tuple[float, float, float]) -> NDArray[np.float64]:
    """(N, 3) ECEF metres -> (N, 3) east/north/up metres at ``origin_lla`` (deg, deg, m)."""
    e, n, u = pymap3d.ecef2enu(p_ecef_m[:, 0], p_ecef_m[:, 1], p_ecef_m[:, 2], *origin_lla)
    return np.column_stack([e, n, u])


def blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.MapView(origin="map", name="map"), rrb.Spatial3DView(origin="enu", name="ENU")),
            rrb.Vertical(rrb.Spatial2DView(origin="sky", name="sky plot"),
                         rrb.TimeSeriesView(origin="error", name="horizontal error"),
                         rrb.TimeSeriesView(origin="residuals", name="residuals"),
                         rrb.TimeSeriesView(origin="p_nlos", name="p(NLOS) per satellite")),
        ),
        collapse_panels=True,
    )


def log_run(result, log, h_err_m: NDArray | None = None, *, save: Path | None = None, spawn: bool = True,
            app_id: str = "fgo-run", recording_id: str | None = None) -> None:
    """Send a :class:`~fgo.run.RunResult` (with its :class:`~gnss_io.types.GnssLog`) to Rerun.

    With ``save`` write an ``.rrd`` file (reproducible: no log-time stamps); otherwise spawn
    or connect to a viewer when ``spawn`` (a failure to start one is a warning, not an error).
    """
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id or f"{app_id}-{result.gate}")
    if save is not None:
        save = Path(save)
        if not save.parent.is_dir():
            raise FgoError(f"{save.parent}: folder for --save does not exist")
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(str(save), default_blueprint=blueprint())
    elif spawn:
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # A viewer cannot open here; spawning one would leave a stray process behind.
            logger.warning("no display for the Rerun viewer; use --save FILE.rrd (or --no-viewer)")
            return
        try:
            rec.spawn(default_blueprint=blueprint())
        except Exception as err:  # no viewer binary / no display: the run itself succeeded
            logger.warning("could not start the Rerun viewer (%s); use --save FILE.rrd", err)
            return
    else:
        return
    _log_all(rr, rec, result, log, h_err_m)
    rec.flush()
    if save is not None:
        rec.disconnect()


def _log_all(rr, rec, result, log, h_err_m) -> None:
    t0 = float(result.t_gps_s[0])
    ok = np.all(np.isfinite(result.p_ecef_m), axis=1)
    t_rel = result.t_gps_s - t0
    origin = result.origin_ecef_m if np.all(np.isfinite(result.origin_ecef_m)) else (
        result.p_ecef_m[ok][0] if ok.any() else None)
    if origin is None:
        return
    origin_lla = tuple(pymap3d.ecef2geodetic(*origin))

    def tcol(t):
        return time_column(rr, t)

    geo = lat_lon_deg

    def enu(p):
        return enu_m(p, origin_lla)

    p = result.p_ecef_m[ok]
    rec.log("map/fgo/path", rr.GeoLineStrings(lat_lon=[geo(p)], colors=[[60, 120, 255]], radii=rr.Radius.ui_points(2.0)),
            static=True)
    rec.send_columns("map/fgo/position", indexes=tcol(t_rel[ok]), columns=rr.GeoPoints.columns(positions=geo(p)))
    rec.log("enu/fgo/path", rr.LineStrips3D([enu(p)], colors=[[60, 120, 255]]), static=True)
    rec.send_columns("enu/fgo/position", indexes=tcol(t_rel[ok]), columns=rr.Points3D.columns(positions=enu(p)))
    if log.truth is not None and len(log.truth) > 1:
        tr = log.truth
        good = np.all(np.isfinite(tr.p_ecef_m), axis=1)
        pt = tr.p_ecef_m[good]
        rec.log("map/reference/path", rr.GeoLineStrings(lat_lon=[geo(pt)], colors=[[120, 120, 120]]), static=True)
        rec.send_columns("map/reference/position", indexes=tcol(tr.t_gps_s[good] - t0),
                         columns=rr.GeoPoints.columns(positions=geo(pt)))
        rec.log("enu/reference/path", rr.LineStrips3D([enu(pt)], colors=[[120, 120, 120]]), static=True)

    # Sky plot: per epoch a variable number of satellites (partitioned column).
    el_deg, az = np.rad2deg(result.el_rad), result.az_rad
    fin = np.isfinite(el_deg) & np.isfinite(az)
    r = 90.0 - np.clip(el_deg, 0.0, 90.0)
    xy = np.column_stack([r * np.sin(az), -r * np.cos(az)])  # image y grows downwards: north up
    colors = np.where(result.keep[:, None], _GREEN, _RED)
    epochs = result.obs_epoch[fin]
    lengths = np.bincount(epochs, minlength=result.n_epochs)
    has = lengths > 0
    rec.send_columns("sky/satellites", indexes=tcol(t_rel[has]),
                     columns=rr.Points2D.columns(positions=xy[fin], colors=colors[fin],
                                                 radii=np.full(int(fin.sum()), 2.0)).partition(lengths[has]))
    rings = [np.column_stack([rr_ * np.sin(a), -rr_ * np.cos(a)]) for rr_ in (30.0, 60.0, 90.0)
             for a in [np.linspace(0, 2 * np.pi, 73)]]
    rec.log("sky/grid", rr.LineStrips2D(rings, colors=[[90, 90, 90]]), static=True)

    # Residuals and p(NLOS) per satellite, horizontal error.
    sat = log.obs.sat_id[result.obs_row]
    t_obs = t_rel[result.obs_epoch]
    for prefix, values in (("residuals", result.residual_m), ("p_nlos", result.p_nlos)):
        values = np.asarray(values, dtype=np.float64)
        finite = np.isfinite(values)
        for s in np.unique(sat[finite]):  # one series per satellite with a value
            m = finite & (sat == s)
            rec.send_columns(f"{prefix}/{s}", indexes=tcol(t_obs[m]), columns=rr.Scalars.columns(scalars=values[m]))
    if h_err_m is not None:
        m = np.isfinite(h_err_m)
        if m.any():
            rec.send_columns("error/horizontal_m", indexes=tcol(t_rel[m]), columns=rr.Scalars.columns(scalars=h_err_m[m]))
