"""Scoring a run against the log's reference, and the result files of ``fgo-run``.

The metrics themselves (horizontal error, divergence) are :mod:`gnss_io.metrics`.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from gnss_io.metrics import Divergence, HorizontalErrorStats, divergence, error_stats_m, horizontal_errors_m
from fgo.run import RunResult
from gnss_io.reference import truth_point
from gnss_io.trajectory_csv import write_trajectory_csv
from plumbing.products import write_columns_csv, write_json
from gnss_io.types import GnssLog, gps_week_tow

__all__ = [
    "run_errors_m",
    "Accuracy",
    "RunSummary",
    "summarize",
    "EpochCounts",
    "epoch_counts",
    "write_outputs",
    "OUTPUT_FILES",
]

logger = logging.getLogger(__name__)

OUTPUT_FILES = ["trajectory.csv", "excluded.csv", "summary.json"]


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
    clock_jumps : receiver clock jumps detected (clocks re-initialised). key_interval_s :
    the key interval used (``--key-interval``, "auto" resolved; 0: states at every epoch).
    key_states : smoother epochs with states of their own (the rest were carried onto them).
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
    key_interval_s: float
    key_states: int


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
        clock_jumps=int(result.clock_jumps), key_interval_s=float(result.key_interval_s),
        key_states=int(result.key_states))


@dataclass(frozen=True)
class Accuracy:
    """A run against the log's reference (``summary.json``: ``truth_point``, ``h_*_m``,
    ``*_online_m``, ``diverged``, ``divergence_*``; docs/fgo.md).

    ``truth_point``: which point the reference describes (:func:`truth_point`); ``final`` /
    ``online``: horizontal errors (m) of the final (smoothed) and the online trajectory;
    ``divergence``: of the final trajectory (:func:`gnss_io.metrics.divergence`).
    """

    truth_point: str
    final: HorizontalErrorStats
    online: HorizontalErrorStats
    divergence: Divergence

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"truth_point": self.truth_point, **asdict(self.final)}
        out.update({f"{k[:-2]}_online_m" if k.endswith("_m") else f"{k}_online": v
                    for k, v in asdict(self.online).items()})
        d = self.divergence
        out.update({"diverged": d.diverged, "divergence_longest_s": d.longest_s, "divergence_total_s": d.total_s,
                    "divergence_threshold_m": d.threshold_m, "divergence_min_duration_s": d.min_duration_s})
        return out


@dataclass(frozen=True)
class RunSummary:
    """What ``fgo-run`` reports about one run (``summary.json`` is :meth:`to_dict`; keys in docs/fgo.md).

    gate, log : the gate's name and the log's path. epochs : epochs of the run.
    counts : what happened to them (:class:`EpochCounts`). duration_s : GPS time spanned, s.
    wall_s : the run's wall time, s; timings_s splits it. n_obs / n_kept : candidate
    observations, those the gate kept. resets : GTSAM failures recovered locally.
    systems : constellations with a clock state. accuracy : against the log's reference
    (None without one). settings : the options of the run (``fgo-run``), None if not given.
    read_s : time to read the log, s (``fgo-run`` only).
    """

    gate: str
    log: str
    epochs: int
    counts: EpochCounts
    duration_s: float
    wall_s: float
    n_obs: int
    n_kept: int
    resets: int
    systems: tuple[str, ...]
    timings_s: dict[str, float]
    accuracy: Accuracy | None = None
    settings: dict[str, Any] | None = None
    read_s: float | None = None

    @property
    def epochs_per_s(self) -> float:
        return self.epochs / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def realtime_factor(self) -> float:
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def n_excluded(self) -> int:
        return self.n_obs - self.n_kept

    @property
    def h_rmse_m(self) -> float | None:
        """Horizontal RMSE of the final trajectory, m; None without a reference."""
        return None if self.accuracy is None else self.accuracy.final.h_rmse_m

    @property
    def diverged(self) -> bool | None:
        """The final trajectory diverged (:mod:`gnss_io.metrics`); None without a reference."""
        return None if self.accuracy is None else self.accuracy.divergence.diverged

    def to_dict(self) -> dict[str, Any]:
        """The ``summary.json`` content, keys in their documented order."""
        out: dict[str, Any] = {
            "gate": self.gate,
            "log": self.log,
            "epochs": self.epochs,
            **asdict(self.counts),
            "duration_s": self.duration_s,
            "wall_s": self.wall_s,
            "epochs_per_s": self.epochs_per_s,
            "realtime_factor": self.realtime_factor,
            "n_obs": self.n_obs,
            "n_kept": self.n_kept,
            "n_excluded": self.n_excluded,
            "resets": self.resets,
            "systems": list(self.systems),
            "timings_s": dict(self.timings_s),
        }
        if self.accuracy is not None:
            out.update(self.accuracy.to_dict())
        if self.settings:
            out["settings"] = self.settings
        if self.read_s is not None:
            out["read_s"] = self.read_s
        return out


def summarize(result: RunResult, log: GnssLog, *, log_path: str = "", settings: dict[str, Any] | None = None,
              read_s: float | None = None) -> RunSummary:
    """The :class:`RunSummary` of ``result`` on ``log`` (``read_s``: time to read the log, s)."""
    accuracy = None
    if log.truth is not None and len(log.truth) >= 2:
        err, err_online = run_errors_m(result, log)
        accuracy = Accuracy(truth_point(log), error_stats_m(err), error_stats_m(err_online),
                            divergence(result.t_gps_s, err))
    return RunSummary(
        gate=result.gate, log=log_path, epochs=result.n_epochs, counts=epoch_counts(result),
        duration_s=result.duration_s, wall_s=result.wall_s, n_obs=int(result.keep.size),
        n_kept=int(result.keep.sum()), resets=result.resets, systems=tuple(result.systems),
        timings_s=dict(result.timings_s), accuracy=accuracy, settings=settings, read_s=read_s)


def write_outputs(out_dir: Path, result: RunResult, log: GnssLog, summary: Mapping[str, Any]) -> None:
    """``trajectory.csv`` (one row per epoch), ``excluded.csv`` (one row per excluded
    observation) and ``summary.json`` (``summary``: its content, e.g. :meth:`RunSummary.to_dict`)
    in ``out_dir`` (which must exist).

    ``trajectory.csv`` carries ``sdn_m, sde_m, sdu_m`` (standard deviation of the final antenna
    position, north/east/up, m; empty where none) when the run computed them
    (``RunResult.p_sd_enu_m`` not None); ``fgo-export`` writes them to the ``.pos``."""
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
    if result.p_sd_enu_m is not None:  # RTKLIB's order: north, east, up (m); empty where none
        sd = np.asarray(result.p_sd_enu_m, dtype=np.float64)
        extra.update({"sdn_m": sd[:, 1], "sde_m": sd[:, 0], "sdu_m": sd[:, 2]})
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
