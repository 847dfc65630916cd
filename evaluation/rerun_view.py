"""Rerun recordings of runs: one code path for ``fgo-run --save`` (one run) and
``fgo-compare --save`` (every gate side by side); a single run is the comparison of one run.

Timelines (every entity is logged on both):

- ``gps_time`` — a timestamp: the epoch's GPS time as nanoseconds after 1970-01-01 on the
  GPS scale (the MCAP log time of :func:`gnss_io.log.log_time_ns`; no leap seconds, so the
  viewer's clock reads GPST, 18 s ahead of UTC since 2017);
- ``elapsed`` — a duration: seconds since the first epoch of the (first) run.

Entity tree; ``<gate>`` is the run's label made path-safe (:func:`evaluation.compare.entity_name`):

- ``map/reference/{path,position}``, ``map/<gate>/{path,position}``: GeoLineStrings (static,
  the whole path) and GeoPoints (the current position) in WGS84;
- ``enu/reference/path``, ``enu/<gate>/{path,position}``: the same in ENU metres at one origin
  (the reference's first point, else the first run's navigation origin);
- ``error/<gate>``: horizontal error against the reference (m), all gates in one plot, each
  series named after its gate and coloured (static ``SeriesLines``);
- ``sky/<gate>/used``, ``sky/<gate>/excluded``: per epoch the gate's used (green) and excluded
  (red) satellites at (x, y) = (90° − el)·(sin az, −cos az) (north up), labelled with the
  satellite id; epochs without exclusions log an empty list, so no stale points linger;
  ``sky/<gate>/grid``: static 30°/60°/90° elevation rings, labelled;
- ``residuals/<gate>/<sat>``: post-fit pseudorange residual per satellite (m), series named
  by the satellite id;
- ``p_nlos/<gate>/<sat>``: the gate's p(NLOS) per satellite, only for gates that give one
  (learned gates, oracle); a rule gate has neither the entities nor the view.

Blueprint: map and ENU views (every trajectory and the reference) on the left; on the right
the error plot, one sky plot per gate, then residuals and p(NLOS) (a tab per gate). Everything
is sent column-wise (``rr.send_columns``): a 10-minute 10 Hz run logs in well under a second.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d
from numpy.typing import NDArray

from gnss_io.types import GPS_UNIX_OFFSET_S, GnssLog
from plumbing.errors import FgoError

__all__ = [
    "ViewRun",
    "blueprint",
    "enu_m",
    "gate_entities",
    "gps_time_ns",
    "lat_lon_deg",
    "log_run",
    "log_runs",
    "time_columns",
]

logger = logging.getLogger(__name__)

_GREEN = np.array([40, 200, 80], dtype=np.uint8)
_RED = np.array([230, 50, 50], dtype=np.uint8)
_REF = [120, 120, 120]
_GRID = [90, 90, 90]
_RINGS_DEG = (30.0, 60.0, 90.0)


@dataclass(frozen=True)
class ViewRun:
    """One run as the recording shows it: ``key`` its label, ``result`` a
    :class:`~fgo.run.RunResult`, ``h_err_m`` (E,) horizontal error per epoch (m, NaN without
    reference), ``color`` ``"#rrggbb"`` (None: :func:`evaluation.plots.gate_color`)."""

    key: str
    result: object
    h_err_m: NDArray[np.float64]
    color: str | None = None


def gps_time_ns(t_gps_s: NDArray) -> NDArray[np.int64]:
    """(N,) GPS seconds since 1980-01-06 -> (N,) ns after 1970-01-01 on the GPS scale, rounded to
    the microsecond (a float64 ``t_gps_s`` resolves 0.24 µs today, so finer digits are float
    noise: 10 Hz epochs show as .100000 s, not .099999905). Whole seconds and the fraction are
    converted apart (no 1e18-sized float product)."""
    t = np.asarray(t_gps_s, dtype=np.float64)
    whole = np.floor(t)
    return ((whole.astype(np.int64) + int(GPS_UNIX_OFFSET_S)) * 1_000_000_000
            + np.round((t - whole) * 1e6).astype(np.int64) * 1000)


def time_columns(rr, t_gps_s: NDArray, t0_gps_s: float) -> list:
    """The ``gps_time`` (timestamp, GPS scale) and ``elapsed`` (duration since ``t0_gps_s``)
    index columns for ``t_gps_s`` (GPS seconds since 1980-01-06)."""
    t = np.asarray(t_gps_s, dtype=np.float64)
    return [rr.TimeColumn("gps_time", timestamp=gps_time_ns(t).astype("datetime64[ns]")),
            rr.TimeColumn("elapsed", duration=t - t0_gps_s)]


def lat_lon_deg(p_ecef_m: NDArray) -> NDArray[np.float64]:
    """(N, 3) ECEF metres -> (N, 2) latitude/longitude in degrees for ``rr.GeoPoints``."""
    lat, lon, _ = pymap3d.ecef2geodetic(p_ecef_m[:, 0], p_ecef_m[:, 1], p_ecef_m[:, 2])
    return np.column_stack([lat, lon])


def enu_m(p_ecef_m: NDArray, origin_lla: tuple[float, float, float]) -> NDArray[np.float64]:
    """(N, 3) ECEF metres -> (N, 3) east/north/up metres at ``origin_lla`` (deg, deg, m)."""
    e, n, u = pymap3d.ecef2enu(p_ecef_m[:, 0], p_ecef_m[:, 1], p_ecef_m[:, 2], *origin_lla)
    return np.column_stack([e, n, u])


def _entity(label: str) -> str:
    from evaluation.compare import entity_name

    return entity_name(label)


def _has_p_nlos(result) -> bool:
    return bool(np.isfinite(np.asarray(result.p_nlos, dtype=np.float64)).any())


def gate_entities(label: str) -> tuple[str, ...]:
    """Entity paths every run gets in the recording (what tests look for)."""
    k = _entity(label)
    return (f"map/{k}/path", f"map/{k}/position", f"enu/{k}/path", f"enu/{k}/position", f"error/{k}",
            f"sky/{k}/used", f"sky/{k}/excluded")


def blueprint(labels: Sequence[str], *, p_nlos: Sequence[str] = ()):
    """Map + ENU on the left; error plot, one sky plot per gate, residuals and (for the gates
    in ``p_nlos``) p(NLOS) on the right. ``labels``: the runs' labels in order."""
    import rerun.blueprint as rrb

    def per_gate(prefix: str, title: str, keys: Sequence[str]):
        views = [rrb.TimeSeriesView(origin=f"{prefix}/{_entity(k)}", name=f"{title}: {k}") for k in keys]
        return views[0] if len(views) == 1 else rrb.Tabs(*views, name=title)

    skies = [rrb.Spatial2DView(origin=f"sky/{_entity(k)}", name=f"sky: {k} (excluded red)") for k in labels]
    right = [rrb.TimeSeriesView(origin="error", name="horizontal error (m)"),
             skies[0] if len(skies) == 1 else rrb.Grid(*skies, grid_columns=2, name="sky plots: excluded red"),
             per_gate("residuals", "residuals (m)", labels)]
    shares = [1, 2, 1]
    if p_nlos:
        right.append(per_gate("p_nlos", "p(NLOS)", p_nlos))
        shares.append(1)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.MapView(origin="map", name="map"), rrb.Spatial3DView(origin="enu", name="ENU")),
            rrb.Vertical(*right, row_shares=shares),
        ),
        collapse_panels=True,
    )


def log_run(result, log: GnssLog, h_err_m: NDArray | None = None, *, save: Path | None = None, spawn: bool = True,
            app_id: str = "fgo-run", recording_id: str | None = None) -> None:
    """Send one :class:`~fgo.run.RunResult` (with its log) to Rerun: :func:`log_runs` of one run,
    labelled with the gate's name. ``h_err_m`` (E,): horizontal error (m), None: no reference."""
    err = np.full(result.n_epochs, np.nan) if h_err_m is None else np.asarray(h_err_m, dtype=np.float64)
    log_runs([ViewRun(result.gate, result, err)], log, save=save, spawn=spawn, app_id=app_id,
             recording_id=recording_id or f"{app_id}-{result.gate}")


def log_runs(runs: Sequence[ViewRun], log: GnssLog, *, save: Path | None = None, spawn: bool = False,
             app_id: str = "fgo-compare", recording_id: str | None = None) -> None:
    """Send every run to one Rerun recording.

    With ``save``: write an ``.rrd`` (without log-time stamps, so equal inputs give equal
    files); otherwise spawn a viewer when ``spawn`` (no display, or a failure to start one, is a
    warning: the run itself succeeded); otherwise do nothing.
    """
    import rerun as rr

    if not runs:
        raise ValueError("log_runs: no runs")
    rec = rr.RecordingStream(app_id, recording_id=recording_id or app_id)
    bp = blueprint([r.key for r in runs], p_nlos=[r.key for r in runs if _has_p_nlos(r.result)])
    if save is not None:
        save = Path(save)
        if not save.parent.is_dir():
            raise FgoError(f"{save.parent}: folder for --save does not exist")
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(str(save), default_blueprint=bp)
    elif spawn:
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # A viewer cannot open here; spawning one would leave a stray process behind.
            logger.warning("no display for the Rerun viewer; use --save FILE.rrd (or --no-viewer)")
            return
        try:
            rec.spawn(default_blueprint=bp)
        except Exception as err:  # noqa: BLE001 -- no viewer binary / no display: the run itself succeeded
            logger.warning("could not start the Rerun viewer (%s); use --save FILE.rrd", err)
            return
    else:
        return
    _log_all(rr, rec, runs, log)
    rec.flush()
    if save is not None:
        rec.disconnect()


def _rgb(hex_color: str) -> list[int]:
    h = hex_color.lstrip("#")
    return [int(h[i:i + 2], 16) for i in (0, 2, 4)]


def _origin(runs: Sequence[ViewRun], log: GnssLog) -> NDArray | None:
    if log.truth is not None and len(log.truth) > 0:
        good = np.all(np.isfinite(log.truth.p_ecef_m), axis=1)
        if good.any():
            return log.truth.p_ecef_m[good][0]
    for r in runs:
        if np.all(np.isfinite(r.result.origin_ecef_m)):
            return r.result.origin_ecef_m
        ok = np.all(np.isfinite(r.result.p_ecef_m), axis=1)
        if ok.any():
            return r.result.p_ecef_m[ok][0]
    return None


def _log_all(rr, rec, runs: Sequence[ViewRun], log: GnssLog) -> None:
    from evaluation.plots import gate_color

    origin = _origin(runs, log)
    if origin is None:
        logger.warning("no position in any run: nothing to log")
        return
    t0 = float(runs[0].result.t_gps_s[0])
    origin_lla = tuple(pymap3d.ecef2geodetic(*origin))

    def tcol(t):
        return time_columns(rr, t, t0)

    def enu(p):
        return enu_m(p, origin_lla)

    geo = lat_lon_deg
    if log.truth is not None and len(log.truth) > 1:
        tr = log.truth
        good = np.all(np.isfinite(tr.p_ecef_m), axis=1)
        pt = tr.p_ecef_m[good]
        rec.log("map/reference/path", rr.GeoLineStrings(lat_lon=[geo(pt)], colors=[_REF]), static=True)
        rec.send_columns("map/reference/position", indexes=tcol(tr.t_gps_s[good]),
                         columns=rr.GeoPoints.columns(positions=geo(pt)))
        rec.log("enu/reference/path", rr.LineStrips3D([enu(pt)], colors=[_REF]), static=True)

    a = np.linspace(0.0, 2.0 * np.pi, 73)
    rings = [np.column_stack([r_ * np.sin(a), -r_ * np.cos(a)]) for r_ in _RINGS_DEG]
    ring_labels = [f"{90.0 - r_:.0f}°" for r_ in _RINGS_DEG]
    for i, run in enumerate(runs):
        k = _entity(run.key)
        res = run.result
        color = _rgb(run.color or gate_color(run.key, i))
        ok = np.all(np.isfinite(res.p_ecef_m), axis=1)
        if ok.any():
            p = res.p_ecef_m[ok]
            tiled = np.tile(color, (len(p), 1))
            rec.log(f"map/{k}/path", rr.GeoLineStrings(lat_lon=[geo(p)], colors=[color],
                                                       radii=rr.Radius.ui_points(2.0)), static=True)
            rec.send_columns(f"map/{k}/position", indexes=tcol(res.t_gps_s[ok]),
                             columns=rr.GeoPoints.columns(positions=geo(p), colors=tiled))
            rec.log(f"enu/{k}/path", rr.LineStrips3D([enu(p)], colors=[color]), static=True)
            rec.send_columns(f"enu/{k}/position", indexes=tcol(res.t_gps_s[ok]),
                             columns=rr.Points3D.columns(positions=enu(p), colors=tiled))

        rec.log(f"error/{k}", rr.SeriesLines(colors=[color], names=[run.key]), static=True)
        m = np.isfinite(run.h_err_m)
        if m.any():
            rec.send_columns(f"error/{k}", indexes=tcol(res.t_gps_s[m]),
                             columns=rr.Scalars.columns(scalars=run.h_err_m[m]))

        _log_sky(rr, rec, f"sky/{k}", res, log, tcol)
        rec.log(f"sky/{k}/grid", rr.LineStrips2D(rings, colors=[_GRID], labels=ring_labels), static=True)
        _log_per_satellite(rr, rec, k, res, log, tcol)


def _log_sky(rr, rec, base: str, res, log: GnssLog, tcol) -> None:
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
        rec.send_columns(f"{base}/{name}", indexes=tcol(res.t_gps_s[epochs_with_obs]),
                         columns=rr.Points2D.columns(positions=xy[sel], colors=np.tile(rgb, (n, 1)),
                                                     radii=np.full(n, 2.5), labels=sat[sel]).partition(lengths))


def _log_per_satellite(rr, rec, k: str, res, log: GnssLog, tcol) -> None:
    """``residuals/<k>/<sat>`` and ``p_nlos/<k>/<sat>``: one named series per satellite that has a value."""
    sat = log.obs.sat_id[res.obs_row].astype(str)
    t_obs = res.t_gps_s[res.obs_epoch]
    for prefix, values in (("residuals", res.residual_m), ("p_nlos", res.p_nlos)):
        values = np.asarray(values, dtype=np.float64)
        finite = np.isfinite(values)
        if not finite.any():
            continue  # e.g. a rule gate's p(NLOS): no entity, no view
        order = np.argsort(sat[finite], kind="stable")
        s_sorted, t_sorted, v_sorted = sat[finite][order], t_obs[finite][order], values[finite][order]
        names, starts = np.unique(s_sorted, return_index=True)
        ends = np.append(starts[1:], len(s_sorted))
        for s, a, b in zip(names.tolist(), starts.tolist(), ends.tolist()):
            path = f"{prefix}/{k}/{s}"
            rec.log(path, rr.SeriesLines(names=[s]), static=True)
            rec.send_columns(path, indexes=tcol(t_sorted[a:b]), columns=rr.Scalars.columns(scalars=v_sorted[a:b]))
