"""One Rerun recording with every gate of a comparison side by side (``fgo-compare --save``).

Entity tree (timeline ``gps_time``: a duration since the log's first epoch, as in
:mod:`evaluation.rerun_view`); ``<gate>`` is the run's label made path-safe
(:func:`evaluation.compare.entity_name`):

- ``map/reference/{path,position}``, ``map/<gate>/{path,position}``: GeoLineStrings
  (static, the whole path) and GeoPoints (the current position) in WGS84;
- ``enu/reference/path``, ``enu/<gate>/{path,position}``: the same in ENU metres at one
  origin (the reference's first point, else the first run's navigation origin);
- ``error/<gate>``: horizontal error against the reference (m), all gates in one plot,
  each with its name and colour (static ``SeriesLines``);
- ``sky/<gate>/used``, ``sky/<gate>/excluded``: per epoch the gate's used (green) and
  excluded (red) satellites at (x, y) = (90° − el)·(sin az, −cos az), labelled with the
  satellite id (north up); ``sky/<gate>/grid``: 30°/60°/90° rings. Epochs without
  exclusions log an empty list, so no stale points linger.

Blueprint: map and ENU views (every trajectory and the reference) on the left, the error
plot and a grid of one sky plot per gate on the right. Everything is sent column-wise.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import pymap3d
from numpy.typing import NDArray

from evaluation.compare import Comparison, entity_name
from evaluation.plots import gate_color
from evaluation.rerun_view import enu_m, lat_lon_deg, time_column
from plumbing.errors import FgoError
from gnss_io.types import GnssLog

__all__ = ["comparison_blueprint", "log_comparison", "gate_entities"]

logger = logging.getLogger(__name__)

_GREEN = np.array([40, 200, 80], dtype=np.uint8)
_RED = np.array([230, 50, 50], dtype=np.uint8)
_REF = [120, 120, 120]


def _rgb(hex_color: str) -> list[int]:
    h = hex_color.lstrip("#")
    return [int(h[i:i + 2], 16) for i in (0, 2, 4)]


def gate_entities(label: str) -> tuple[str, ...]:
    """Entity paths a gate's run gets in the recording (what tests look for)."""
    k = entity_name(label)
    return (f"map/{k}/path", f"map/{k}/position", f"enu/{k}/path", f"enu/{k}/position", f"error/{k}",
            f"sky/{k}/used", f"sky/{k}/excluded")


def comparison_blueprint(labels: Sequence[str]):
    """Map + ENU on the left; error plot and one sky plot per gate on the right."""
    import rerun.blueprint as rrb

    skies = [rrb.Spatial2DView(origin=f"sky/{entity_name(k)}", name=f"sky: {k}") for k in labels]
    n_cols = 2 if len(skies) > 1 else 1
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.MapView(origin="map", name="map (all gates)"),
                         rrb.Spatial3DView(origin="enu", name="ENU (all gates)")),
            rrb.Vertical(rrb.TimeSeriesView(origin="error", name="horizontal error (m)"),
                         rrb.Grid(*skies, grid_columns=n_cols, name="sky plots: excluded satellites red"),
                         row_shares=[1, 2]),
        ),
        collapse_panels=True,
    )


def log_comparison(comp: Comparison, log: GnssLog, *, save: Path | None = None, spawn: bool = False,
                   app_id: str = "fgo-compare", recording_id: str | None = None) -> None:
    """Send every run of ``comp`` to one Rerun recording.

    With ``save``: write an ``.rrd`` (without log-time stamps, so equal inputs give equal
    files); otherwise spawn a viewer when ``spawn`` (failure to start one is a warning).
    """
    import rerun as rr

    rec = rr.RecordingStream(app_id, recording_id=recording_id or f"{app_id}-{Path(comp.log_path).stem or 'log'}")
    bp = comparison_blueprint(comp.keys)
    if save is not None:
        save = Path(save)
        if not save.parent.is_dir():
            raise FgoError(f"{save.parent}: folder for --save does not exist")
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(str(save), default_blueprint=bp)
    elif spawn:
        try:
            rec.spawn(default_blueprint=bp)
        except Exception as err:  # no viewer binary or display: the comparison itself succeeded
            logger.warning("could not start the Rerun viewer (%s); use --save FILE.rrd", err)
            return
    else:
        return
    _log_all(rr, rec, comp, log)
    rec.flush()
    if save is not None:
        rec.disconnect()


def _origin(comp: Comparison, log: GnssLog) -> NDArray | None:
    if log.truth is not None and len(log.truth) > 0:
        good = np.all(np.isfinite(log.truth.p_ecef_m), axis=1)
        if good.any():
            return log.truth.p_ecef_m[good][0]
    for r in comp.runs:
        if np.all(np.isfinite(r.result.origin_ecef_m)):
            return r.result.origin_ecef_m
        ok = np.all(np.isfinite(r.result.p_ecef_m), axis=1)
        if ok.any():
            return r.result.p_ecef_m[ok][0]
    return None


def _log_all(rr, rec, comp: Comparison, log: GnssLog) -> None:
    origin = _origin(comp, log)
    if origin is None:
        logger.warning("no position in any run: nothing to log")
        return
    t0 = float(comp.runs[0].result.t_gps_s[0])
    origin_lla = tuple(pymap3d.ecef2geodetic(*origin))

    def tcol(t):
        return time_column(rr, t)

    geo = lat_lon_deg

    def enu(p):
        return enu_m(p, origin_lla)

    if log.truth is not None and len(log.truth) > 1:
        tr = log.truth
        good = np.all(np.isfinite(tr.p_ecef_m), axis=1)
        pt = tr.p_ecef_m[good]
        rec.log("map/reference/path", rr.GeoLineStrings(lat_lon=[geo(pt)], colors=[_REF]), static=True)
        rec.send_columns("map/reference/position", indexes=tcol(tr.t_gps_s[good] - t0),
                         columns=rr.GeoPoints.columns(positions=geo(pt)))
        rec.log("enu/reference/path", rr.LineStrips3D([enu(pt)], colors=[_REF]), static=True)

    rings = [np.column_stack([r_ * np.sin(a), -r_ * np.cos(a)]) for r_ in (30.0, 60.0, 90.0)
             for a in [np.linspace(0, 2 * np.pi, 73)]]
    for i, run in enumerate(comp.runs):
        k = entity_name(run.key)
        res = run.result
        color = _rgb(gate_color(run.key, i))
        t_rel = res.t_gps_s - t0
        ok = np.all(np.isfinite(res.p_ecef_m), axis=1)
        if ok.any():
            p = res.p_ecef_m[ok]
            rec.log(f"map/{k}/path", rr.GeoLineStrings(lat_lon=[geo(p)], colors=[color],
                                                       radii=rr.Radius.ui_points(2.0)), static=True)
            rec.send_columns(f"map/{k}/position", indexes=tcol(t_rel[ok]),
                             columns=rr.GeoPoints.columns(positions=geo(p), colors=np.tile(color, (len(p), 1))))
            rec.log(f"enu/{k}/path", rr.LineStrips3D([enu(p)], colors=[color]), static=True)
            rec.send_columns(f"enu/{k}/position", indexes=tcol(t_rel[ok]),
                             columns=rr.Points3D.columns(positions=enu(p), colors=np.tile(color, (len(p), 1))))

        rec.log(f"error/{k}", rr.SeriesLines(colors=[color], names=[run.key]), static=True)
        m = np.isfinite(run.h_err_m)
        if m.any():
            rec.send_columns(f"error/{k}", indexes=tcol(t_rel[m]), columns=rr.Scalars.columns(scalars=run.h_err_m[m]))

        _log_sky(rr, rec, f"sky/{k}", res, log, t_rel, tcol)
        rec.log(f"sky/{k}/grid", rr.LineStrips2D(rings, colors=[[90, 90, 90]]), static=True)


def _log_sky(rr, rec, base: str, res, log: GnssLog, t_rel: NDArray, tcol) -> None:
    el_deg = np.rad2deg(res.el_rad)
    fin = np.isfinite(el_deg) & np.isfinite(res.az_rad)
    r = 90.0 - np.clip(el_deg, 0.0, 90.0)
    xy = np.column_stack([r * np.sin(res.az_rad), -r * np.cos(res.az_rad)])  # image y grows down: north up
    sat = log.obs.sat_id[res.obs_row].astype(str)
    epochs_with_obs = np.bincount(res.obs_epoch, minlength=res.n_epochs) > 0
    for name, sel, rgb in (("used", fin & res.keep, _GREEN), ("excluded", fin & ~res.keep, _RED)):
        # every epoch that had candidates gets a (possibly empty) list: no stale points
        lengths = np.bincount(res.obs_epoch[sel], minlength=res.n_epochs)[epochs_with_obs]
        n = int(sel.sum())
        rec.send_columns(f"{base}/{name}", indexes=tcol(t_rel[epochs_with_obs]),
                         columns=rr.Points2D.columns(positions=xy[sel], colors=np.tile(rgb, (n, 1)),
                                                     radii=np.full(n, 2.5), labels=sat[sel]).partition(lengths))
