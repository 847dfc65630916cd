"""The observation model shared by the single-point solver and the epoch stream: which receiver
clock a constellation uses, what a pseudorange is corrected by, and how noisy it is.

Noise (vectorised, shape of the inputs; the same forms serve pseudoranges in m and Doppler
range rates in m/s):

- the elevation / C/N0 model (:func:`elevation_cn0_sigma`), the single-point solver's weights:
  σ = σ_zenith / sin(el) · 10^(max(C/N0_ref − C/N0, 0)/20), sin(el) clipped to [0.1, 1];
- where the receiver reports a standard deviation (``pr_std_m``, ``doppler_std_hz``, e.g.
  u-blox RXM-RAWX, the simulator) and the rule uses it (:class:`SigmaRule`):
  σ = hypot(σ_receiver, σ_floor / sin(el)); the floor stands for what the receiver cannot see
  (atmosphere and orbit residuals, multipath).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gnss_io.types import SPEED_OF_LIGHT_MPS

__all__ = ["CLOCK_OF_SYSTEM", "clock_system", "corrected_pseudorange_m", "elevation_cn0_sigma", "SigmaRule"]

#: Receiver clock of each constellation letter: QZSS is steered to GPS time, so it shares GPS's.
CLOCK_OF_SYSTEM = {"G": "G", "J": "G", "R": "R", "E": "E", "C": "C"}


def clock_system(system: ArrayLike) -> NDArray[np.str_]:
    """(N,) receiver-clock letter of each constellation letter in ``system`` ("" for one
    without a clock of its own, e.g. SBAS)."""
    system = np.asarray(system)
    letters, inverse = np.unique(system, return_inverse=True)  # a handful of letters, ~10^5 rows
    mapped = np.array([CLOCK_OF_SYSTEM.get(s, "") for s in letters.tolist()], dtype="<U1")
    return mapped[inverse].reshape(system.shape)


def corrected_pseudorange_m(pr_m: ArrayLike, sat_clk_s: ArrayLike, iono_m: ArrayLike,
                            tropo_m: ArrayLike) -> NDArray[np.float64]:
    """ρ + c·dt_sat − I − T, m: the pseudorange a factor with satellite clock 0 and no atmosphere
    expects (geometric range + Sagnac + receiver clock). Inputs broadcast."""
    return np.asarray(pr_m) + SPEED_OF_LIGHT_MPS * np.asarray(sat_clk_s) - np.asarray(iono_m) - np.asarray(tropo_m)


def elevation_cn0_sigma(el_rad: ArrayLike, cn0_dbhz: ArrayLike, *, sigma_zenith: float,
                        cn0_ref_dbhz: float = 45.0) -> NDArray[np.float64]:
    """σ_zenith / sin(el) · 10^(max(C/N0_ref − C/N0, 0)/20) (unit of ``sigma_zenith``); an unknown
    C/N0 counts as the reference."""
    sin_el = np.clip(np.sin(el_rad), 0.1, 1.0)
    cn0 = np.where(np.isfinite(cn0_dbhz), cn0_dbhz, cn0_ref_dbhz)
    cn0_factor = 10.0 ** (np.maximum(cn0_ref_dbhz - cn0, 0.0) / 20.0)
    return sigma_zenith / sin_el * cn0_factor


@dataclass(frozen=True)
class SigmaRule:
    """The sigma of one observation type (see the module docstring).

    zenith : sigma at zenith and at or above ``cn0_ref_dbhz`` (m for pseudoranges, m/s for
        range rates).
    floor : zenith floor added in quadrature (/ sin el) to a receiver's own std, same unit.
    cn0_ref_dbhz : C/N0 above which the sigma no longer shrinks.
    use_receiver_std : use the receiver's reported std where it gives a positive one.
    """

    zenith: float
    floor: float = 0.0
    cn0_ref_dbhz: float = 45.0
    use_receiver_std: bool = True

    def __call__(self, el_rad: ArrayLike, cn0_dbhz: ArrayLike,
                 receiver_std: ArrayLike | None = None) -> NDArray[np.float64]:
        """Sigma per observation, shape of the inputs; ``receiver_std`` in the rule's unit
        (a Doppler std in Hz times the wavelength)."""
        model = elevation_cn0_sigma(el_rad, cn0_dbhz, sigma_zenith=self.zenith, cn0_ref_dbhz=self.cn0_ref_dbhz)
        if receiver_std is None or not self.use_receiver_std:
            return model
        rx_std = np.asarray(receiver_std)
        sin_el = np.clip(np.sin(el_rad), 0.1, 1.0)
        rx = np.hypot(rx_std, self.floor / sin_el)
        return np.where(np.isfinite(rx_std) & (rx_std > 0), rx, model)
