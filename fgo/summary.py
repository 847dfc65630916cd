"""Scoring a run against the log's reference, and the result files of ``fgo-run``.

Divergence (the definition used everywhere in this toolkit, see docs/fgo.md): a run
**diverged** when its horizontal error stays above ``DIVERGENCE_THRESHOLD_M`` (30 m) for longer
than ``DIVERGENCE_MIN_DURATION_S`` (3 s) without interruption, i.e. the estimate left the road
for several seconds rather than jumped once.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gnss_io.metrics import error_stats_m, horizontal_errors_m
from fgo.run import RunResult
from gnss_io.trajectory_csv import write_trajectory_csv
from plumbing.products import write_columns_csv, write_json
from gnss_io.types import GnssLog, gps_week_tow

__all__ = [
    "DIVERGENCE_THRESHOLD_M",
    "DIVERGENCE_MIN_DURATION_S",
    "Divergence",
    "divergence",
    "truth_point",
    "run_errors_m",
    "summarize",
    "EpochCounts",
    "epoch_counts",
    "write_outputs",
    "OUTPUT_FILES",
]

logger = logging.getLogger(__name__)

DIVERGENCE_THRESHOLD_M = 30.0
DIVERGENCE_MIN_DURATION_S = 3.0
OUTPUT_FILES = ["trajectory.csv", "excluded.csv", "summary.json"]


@dataclass(frozen=True)
class Divergence:
    """``diverged``: some excursion above the threshold lasted longer than the minimum duration.
    ``longest_s``: longest such excursion (0 if none); ``total_s``: summed duration of all
    excursions above the threshold (of any length); ``first_s``: seconds from the first epoch
    to the start of the first excursion that counts as divergence (None if none)."""

    diverged: bool
    longest_s: float
    total_s: float
    threshold_m: float
    min_duration_s: float
    first_s: float | None = None


def divergence(t_gps_s: NDArray, h_err_m: NDArray, *, threshold_m: float = DIVERGENCE_THRESHOLD_M,
               min_duration_s: float = DIVERGENCE_MIN_DURATION_S) -> Divergence:
    """Excursions of the horizontal error ``h_err_m`` (E,) above ``threshold_m``.

    An excursion is a run of consecutive epochs above the threshold; its duration runs from
    its first such epoch to the first epoch after it (so one epoch at 1 Hz lasts 1 s).
    Epochs without a reference (NaN) end an excursion.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        above = np.asarray(h_err_m, dtype=np.float64) > threshold_m  # NaN compares False
    if t.size == 0 or not above.any():
        return Divergence(False, 0.0, 0.0, threshold_m, min_duration_s)
    step = np.median(np.diff(t)) if t.size > 1 else 0.0
    edges = np.diff(np.concatenate([[0], above.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # ends: first epoch after
    t_end = np.where(ends < t.size, t[np.minimum(ends, t.size - 1)], t[-1] + step)
    durations = t_end - t[starts]
    longest = float(durations.max())
    counted = np.flatnonzero(durations > min_duration_s)
    first = float(t[starts[counted[0]]] - t[0]) if counted.size else None
    return Divergence(first is not None, longest, float(durations.sum()), threshold_m, min_duration_s, first)


def truth_point(log: GnssLog) -> str:
    """Which point of the platform the log's reference describes: ``"body"`` or ``"antenna"``.

    Read from the metadata key ``x.truth_point`` when present; simulated logs (``fgo-sim``)
    reference the body origin (IMU); everything else here is a GNSS antenna solution
    (RTK of the same antenna, or a reference receiver whose lever arm the log does not carry).
    """
    declared = log.info.extra.get("truth_point", "")
    if declared in ("body", "antenna"):
        return declared
    return "body" if log.info.source == "fgo-sim" else "antenna"


def run_errors_m(result: RunResult, log: GnssLog) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Horizontal errors (E,) of the final and of the online trajectory; NaN without reference."""
    if log.truth is None or len(log.truth) < 2:
        nan = np.full(result.n_epochs, np.nan)
        return nan, nan.copy()
    body = truth_point(log) == "body"
    p_final = result.p_body_ecef_m if body else result.p_ecef_m
    p_online = result.p_online_body_ecef_m if body else result.p_online_ecef_m
    return (horizontal_errors_m(result.t_gps_s, p_final, log.truth),
            horizontal_errors_m(result.t_gps_s, p_online, log.truth))


@dataclass(frozen=True)
class EpochCounts:
    """What happened to the epochs of a run (``summary.json``; docs/fgo.md, "Hard data").

    epochs_fgo / epochs_predicted / epochs_reset / epochs_restart / epochs_spp /
    epochs_duplicate / epochs_none : epochs per ``status`` (fgo.run.EPOCH_STATUS); they add
    up to the number of epochs. epochs_fgo_any : all epochs with a smoother state (fgo +
    predicted + reset + restart). epochs_predicted_why : predicted epochs by cause,
    ``no_satellites`` (no usable observation) or ``all_excluded`` (the gate or the elevation
    mask removed every one). epochs_skipped : epochs without a smoother state by reason
    (fgo.run.SKIP_REASONS; single-point rows before the smoother started count as
    ``waiting_for_motion`` or not at all when they started it). smoother_resets : GTSAM
    failures recovered locally (restart from the prediction). restarts_after_outage :
    restarts from a fix after more than ``max_prediction_s`` without GNSS factors.
    restarts_after_divergence : restarts from a fix after the smoother stayed more than
    ``divergence_restart_m`` from every fix for ``divergence_restart_s``.
    clock_jumps : receiver clock jumps detected (clocks re-initialised).
    """

    epochs_fgo: int
    epochs_predicted: int
    epochs_reset: int
    epochs_restart: int
    epochs_spp: int
    epochs_duplicate: int
    epochs_none: int
    epochs_fgo_any: int
    epochs_predicted_why: dict[str, int]
    epochs_skipped: dict[str, int]
    smoother_resets: int
    restarts_after_outage: int
    restarts_after_divergence: int
    clock_jumps: int


def epoch_counts(result: RunResult) -> EpochCounts:
    """Counts of :class:`EpochCounts` from a run's per-epoch ``status`` and ``skip_reason``."""
    status = result.status if result.status is not None else result.source
    n = {s: int(np.sum(status == s)) for s in ("fgo", "predicted", "reset", "restart", "spp", "duplicate", "none")}
    pred = status == "predicted"
    why = {"no_satellites": int(np.sum(pred & (result.n_candidates == 0))),
           "all_excluded": int(np.sum(pred & (result.n_candidates > 0)))}
    skipped: dict[str, int] = {}
    if result.skip_reason is not None:
        reasons, c = np.unique(result.skip_reason[result.skip_reason != ""], return_counts=True)
        skipped = {str(r): int(k) for r, k in zip(reasons, c)}
    return EpochCounts(
        epochs_fgo=n["fgo"], epochs_predicted=n["predicted"], epochs_reset=n["reset"], epochs_restart=n["restart"],
        epochs_spp=n["spp"], epochs_duplicate=n["duplicate"], epochs_none=n["none"],
        epochs_fgo_any=n["fgo"] + n["predicted"] + n["reset"] + n["restart"],
        epochs_predicted_why=why, epochs_skipped=skipped, smoother_resets=int(result.resets),
        restarts_after_outage=int(result.restarts), restarts_after_divergence=int(result.restarts_diverged),
        clock_jumps=int(result.clock_jumps))


def summarize(result: RunResult, log: GnssLog, *, log_path: str = "", settings: dict[str, Any] | None = None
              ) -> dict[str, Any]:
    """The ``summary.json`` content (keys in docs/fgo.md)."""
    wall = result.wall_s
    n_obs = int(result.keep.size)
    counts = epoch_counts(result)
    summary: dict[str, Any] = {
        "gate": result.gate,
        "log": log_path,
        "epochs": result.n_epochs,
        **asdict(counts),
        "duration_s": result.duration_s,
        "wall_s": wall,
        "epochs_per_s": result.n_epochs / wall if wall > 0 else float("inf"),
        "realtime_factor": result.duration_s / wall if wall > 0 else float("inf"),
        "n_obs": n_obs,
        "n_kept": int(result.keep.sum()),
        "n_excluded": int(n_obs - result.keep.sum()),
        "resets": result.resets,
        "systems": list(result.systems),
        "timings_s": dict(result.timings_s),
    }
    if log.truth is not None and len(log.truth) >= 2:
        err, err_online = run_errors_m(result, log)
        summary["truth_point"] = truth_point(log)
        summary.update(asdict(error_stats_m(err)))
        online = error_stats_m(err_online)
        summary.update({f"{k[:-2]}_online_m" if k.endswith("_m") else f"{k}_online": v
                        for k, v in asdict(online).items()})
        div = divergence(result.t_gps_s, err)
        summary.update({"diverged": div.diverged, "divergence_longest_s": div.longest_s,
                        "divergence_total_s": div.total_s, "divergence_threshold_m": div.threshold_m,
                        "divergence_min_duration_s": div.min_duration_s})
    if settings:
        summary["settings"] = settings
    return summary


def write_outputs(out_dir: Path, result: RunResult, log: GnssLog, summary: dict[str, Any]) -> None:
    """``trajectory.csv`` (one row per epoch), ``excluded.csv`` (one row per excluded
    observation) and ``summary.json`` in ``out_dir`` (which must exist)."""
    out_dir = Path(out_dir)
    err, _ = run_errors_m(result, log)
    v_enu = _ecef_to_enu_vectors(result.v_ecef_mps, result.p_ecef_m)
    extra: dict[str, NDArray] = {
        "source": result.source,
        "status": result.status if result.status is not None else result.source,
        "x_body_ecef_m": result.p_body_ecef_m[:, 0], "y_body_ecef_m": result.p_body_ecef_m[:, 1],
        "z_body_ecef_m": result.p_body_ecef_m[:, 2],
        "ve_mps": v_enu[:, 0], "vn_mps": v_enu[:, 1], "vu_mps": v_enu[:, 2],
    }
    for j, s in enumerate(result.systems):
        extra[f"clk_{s}_m"] = result.clk_m[:, j]
    extra.update({"drift_mps": result.drift_mps, "n_candidates": result.n_candidates, "n_kept": result.n_kept,
                  "h_err_m": err})
    write_trajectory_csv(out_dir / "trajectory.csv", result.t_gps_s, result.p_ecef_m, extra=extra)

    ex = ~result.keep
    obs = log.obs
    rows = result.obs_row[ex]
    week, tow = gps_week_tow(obs.t_gps_s[rows])
    cols: dict[str, NDArray] = {
        "gps_week": week, "gps_tow_s": tow, "sat_id": obs.sat_id[rows], "signal": obs.signal[rows],
        "el_deg": np.rad2deg(result.el_rad[ex]), "az_deg": np.rad2deg(result.az_rad[ex]),
        "cn0_dbhz": obs.cn0_dbhz[rows], "residual_m": result.residual_m[ex],
        "p_nlos": result.p_nlos[ex], "sigma_pred_m": result.sigma_pred_m[ex],
    }
    write_columns_csv(out_dir / "excluded.csv", cols)
    write_json(out_dir / "summary.json", summary)


def _ecef_to_enu_vectors(v_ecef: NDArray, p_ecef: NDArray) -> NDArray[np.float64]:
    """Rotate (E, 3) ECEF vectors into the local ENU frame at each (E, 3) position (NaN kept)."""
    import pymap3d

    lat, lon, _h = pymap3d.ecef2geodetic(p_ecef[:, 0], p_ecef[:, 1], p_ecef[:, 2])
    e, n, u = pymap3d.uvw2enu(v_ecef[:, 0], v_ecef[:, 1], v_ecef[:, 2], lat, lon)
    return np.column_stack([e, n, u])
