"""The gate's types: what a gate sees of an epoch, what it is told about the receiver, what it returns.

:class:`GateEpoch` is built by the epoch stream (one builder for running, training, evaluation
and labelling); :class:`PredictedState` by the smoother (or from the single-point fix before it
starts); :class:`GateDecision` by the gate. Gate authors import all of them, with the
interface itself, from :mod:`gate.base`.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from gnss_io.types import Epoch

__all__ = ["GateEpoch", "PredictionSource", "PredictedState", "GateDecision"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class GateEpoch:
    """One receiver epoch as the gates see it: candidate observations ``(n,)`` with geometry.

    Attributes
    ----------
    epoch : the candidate observations themselves (a row subset of the log's epoch).
    index : epoch number in the log (0-based).
    obs_row : (n,) row of each observation in the log's :class:`~gnss_io.types.ObservationTable`.
    clock_system : (n,) receiver-clock constellation of each row (``J`` uses ``G``).
    sat_p_ecef_m : (n, 3) satellite position at transmit time, ECEF of that time, m.
    sat_v_ecef_mps : (n, 3) satellite velocity, m/s.
    sat_clk_s : (n,) satellite clock offset (incl. relativity and group delay), s.
    sat_clk_drift_sps : (n,) satellite clock drift, s/s.
    el_rad, az_rad : (n,) elevation and azimuth (clockwise from north) at the receiver, rad.
    pr_corrected_m : (n,) ρ + c·dt_sat − iono − tropo: geometric range + Sagnac + receiver clock.
    pr_sigma_m : (n,) pseudorange sigma of the noise model (elevation and C/N0), m.
    ls_residual_m : (n,) residual of the epoch's single-point LS fix, m (NaN when not used).
    spp_p_ecef_m : (3,) the epoch's single-point fix, NaN when not solved.
    nlos_label : (n,) int8 labels from ``/labels/nlos`` (1 NLOS, 0 LOS, −1 unknown), or None
        when the log has no labels (only the oracle reads them).
    label_pr_error_m : (n,) labelled true pseudorange error, m (NaN unknown), or None.
    """

    epoch: Epoch
    index: int
    obs_row: NDArray[np.int64]
    clock_system: NDArray[np.str_]
    sat_p_ecef_m: FloatArray
    sat_v_ecef_mps: FloatArray
    sat_clk_s: FloatArray
    sat_clk_drift_sps: FloatArray
    el_rad: FloatArray
    az_rad: FloatArray
    pr_corrected_m: FloatArray
    pr_sigma_m: FloatArray
    ls_residual_m: FloatArray
    spp_p_ecef_m: FloatArray
    nlos_label: NDArray[np.int8] | None = None
    label_pr_error_m: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.epoch)

    @property
    def t_gps_s(self) -> float:
        return self.epoch.t_gps_s

    @property
    def sat_id(self) -> NDArray[np.str_]:
        return self.epoch.sat_id

    @property
    def cn0_dbhz(self) -> FloatArray:
        return self.epoch.cn0_dbhz

    @property
    def spp_solved(self) -> bool:
        return bool(np.all(np.isfinite(self.spp_p_ecef_m)))


class PredictionSource(Enum):
    """Where a :class:`PredictedState` comes from."""

    NONE = "none"            # nothing known yet: the gate must work from the epoch alone
    SPP = "spp"              # the epoch's own single-point fix (smoother not started)
    SMOOTHER = "smoother"    # the smoother's estimate at the previous epoch, propagated


@dataclass(frozen=True)
class PredictedState:
    """The receiver state expected at an epoch, before its observations are used.

    Attributes
    ----------
    t_gps_s : epoch time, GPS seconds.
    source : what the prediction is based on.
    p_ecef_m : (3,) antenna phase-centre position, ECEF m (NaN when ``source`` is NONE).
    v_ecef_mps : (3,) antenna velocity, ECEF m/s (NaN when unknown).
    systems : constellation letters naming the entries of ``clk_m``.
    clk_m : (S,) receiver clock bias c·dt_rx per constellation, m (NaN when unknown).
    clk_drift_mps : receiver clock drift c·d(dt_rx)/dt, m/s (NaN when unknown).
    p_sigma_m : one-sigma uncertainty of each position coordinate, m (NaN when unknown).
    """

    t_gps_s: float
    source: PredictionSource
    p_ecef_m: FloatArray
    v_ecef_mps: FloatArray
    systems: tuple[str, ...]
    clk_m: FloatArray
    clk_drift_mps: float = float("nan")
    p_sigma_m: float = float("nan")

    @staticmethod
    def unknown(t_gps_s: float, systems: tuple[str, ...] = ()) -> "PredictedState":
        nan3 = np.full(3, np.nan)
        return PredictedState(t_gps_s, PredictionSource.NONE, nan3, nan3.copy(), systems,
                              np.full(len(systems), np.nan))

    @property
    def known(self) -> bool:
        return self.source is not PredictionSource.NONE and bool(np.all(np.isfinite(self.p_ecef_m)))

    def clock_of(self, clock_system: NDArray[np.str_]) -> FloatArray:
        """Receiver clock (m) for each row's constellation, shape ``(n,)``; NaN if not predicted."""
        out = np.full(np.shape(clock_system), np.nan)
        for j, s in enumerate(self.systems):
            out[clock_system == s] = self.clk_m[j]
        return out


@dataclass(frozen=True)
class GateDecision:
    """A gate's verdict on one epoch, arrays aligned with the epoch's observations ``(n,)``.

    ``keep``: use the observation. ``p_nlos``: probability of NLOS reception (or None).
    ``sigma_m``: predicted pseudorange error magnitude, metres (or None); the smoother's
    sigma with ``--weighting predicted``.
    ``bias_m``: predicted pseudorange bias, metres (measured minus modelled, as the labels'
    ``pr_error_m``), or None; the run subtracts it from the corrected pseudorange (NaN: none).
    ``extra_sigma_m``: an error std, metres, the run adds in quadrature to the observation's
    sigma (de-weighting; NaN or None: none).
    """

    keep: NDArray[np.bool_]
    p_nlos: FloatArray | None = None
    sigma_m: FloatArray | None = None
    bias_m: FloatArray | None = None
    extra_sigma_m: FloatArray | None = None
