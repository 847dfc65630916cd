"""Signal and receiver models: C/N0, code multipath, noise, atmosphere truth, receiver clock.

All kernels are pure numpy functions over arrays of observations.

C/N0. Line of sight: ``cn0_horizon + (cn0_zenith − cn0_horizon)·√sin(el)`` (antenna gain
pattern and path loss folded into one elevation law), a per-system and per-satellite offset,
and a slow AR(1) fluctuation (scintillation, antenna attitude, foliage). A facade reflection
arrives with relative amplitude ``α = 10^(−(L_wall + L_pol)/20)``: the facade's material loss
and the loss of a right-hand circularly polarised antenna receiving the (now mostly
left-hand) reflected wave. With line of sight the two interfere: C/N0 gains
``20·log10|1 + α·e^{jθ}|`` with ``θ = 2π·δ/λ + π``. Without line of sight (NLOS) only the
reflection arrives: C/N0 drops by ``L_wall + L_pol`` plus a random fading term.

Shadowing near the receiver (street trees, buses and lorries in the next lane, lamp posts,
bridges of signs): the land-mobile satellite channel alternates between an unobstructed and a
shadowed state (Lutz et al., IEEE Trans. Veh. Technol. 40(2), 1991). Here the state of each
satellite's signal is a thresholded Gauss–Markov process: shadowed while ``z(t) < Φ⁻¹(p(el))``
with ``z`` a unit AR(1) series of correlation time ``τ`` and the shadowed share
``p(el) = p_horizon + (p_zenith − p_horizon)·sin(el)`` (low satellites cross more
obstacles); while shadowed the signal loses ``max(1 dB, D + σ_D·w(t))`` with ``w`` a second
AR(1) series (the obstacle's depth). It applies to whatever arrives, direct or reflected, and
is what gives line-of-sight signals in a city the weak tail that C/N0 alone cannot tell from
NLOS (measured on the smartLoc drive: LOS C/N0 42.6 dB-Hz mean, docs/simulator.md). Off by
default; the city presets switch it on.

Code tracking. A coherent early-minus-late DLL with correlator spacing ``d`` chips tracks the
composite signal; its error for one reflection of delay ``δ`` is the classical multipath
error envelope (e.g. Braasch, in Parkinson & Spilker 1996, ch. 14)::

    τ_e = α·x·cosθ / (1 + α·cosθ),            x = min(δ, d/2) for δ ≤ 1 − d/2 chips,
    tapering linearly to 0 between 1 − d/2 and 1 + d/2 chips.

NLOS: the tracked signal *is* the reflection, the code error is the whole extra path ``δ``.
Thermal noise: ``σ = σ_45 · 10^{(45 − C/N0)/20}`` for code, carrier and Doppler.

Atmosphere truth (deliberately not the receiver's model): ionosphere = Klobuchar of the
broadcast coefficients × a scenario factor × a per-satellite factor (Klobuchar removes only
about half of the real delay); troposphere = Saastamoinen with the scenario's own pressure,
temperature and humidity instead of the standard atmosphere.

Receiver clock: a TCXO two-state model (bias and drift random walks, white-frequency and
random-walk-frequency noise with ``h0``/``h−2`` Allan coefficients) starting from a small
offset: the receiver keeps its clock steered close to GPS time (|bias| of microseconds), so
the receive time tags it writes differ from true GPS time by microseconds only.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtri

__all__ = [
    "SIGNAL_OF_SYSTEM",
    "CHIP_LENGTH_M",
    "SignalParams",
    "ClockParams",
    "cn0_los_dbhz",
    "shadowing_loss_db",
    "interference_gain_db",
    "code_multipath_m",
    "carrier_multipath_m",
    "noise_scale",
    "saastamoinen_met_m",
    "simulate_clock",
    "ar1_series",
]

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Simulated single-frequency signal per constellation (RINEX 3 code without type letter).
SIGNAL_OF_SYSTEM = {"G": "1C", "E": "1C", "C": "2I", "R": "1C"}
#: Length of one code chip, m: GPS C/A and Galileo E1 1.023 Mcps, BeiDou B1I 2.046 Mcps,
#: GLONASS C/A 0.511 Mcps. Galileo's BOC(1,1) has a peak half as wide as BPSK(1): use ½ chip.
CHIP_LENGTH_M = {"G": 293.05, "E": 146.53, "C": 146.53, "R": 586.71}


@dataclass(frozen=True)
class SignalParams:
    """Receiver and propagation model parameters (see module docstring)."""

    elevation_mask_deg: float = 5.0
    cn0_zenith_dbhz: float = 49.0
    cn0_horizon_dbhz: float = 30.0
    system_offset_db: tuple[tuple[str, float], ...] = (("G", 0.0), ("E", 0.5), ("C", -1.0), ("R", -1.0))
    sat_offset_sigma_db: float = 1.5
    fluct_sigma_db: float = 1.5
    fluct_tau_s: float = 4.0
    polarization_loss_db: float = 3.0
    nlos_fading_sigma_db: float = 2.5
    #: near-receiver shadowing (see module docstring): shadowed share at 0° and 90° elevation
    shadow_share_horizon: float = 0.0
    shadow_share_zenith: float = 0.0
    shadow_tau_s: float = 3.0
    shadow_depth_db: float = 8.0
    shadow_depth_sigma_db: float = 3.0
    track_threshold_dbhz: float = 20.0
    code_sigma45_m: float = 0.4
    phase_sigma45_cyc: float = 0.004
    doppler_sigma45_hz: float = 0.04
    correlator_spacing_chip: float = 0.2
    dll_averaging_s: float = 0.5
    multipath_max_dist_m: float = 40.0
    nlos_max_dist_m: float = 100.0
    scattering: bool = True
    scatter_max_deg: float = 15.0
    scatter_loss_db: float = 5.0
    scatter_loss_dbpdeg: float = 0.5
    iono_scale_range: tuple[float, float] = (0.6, 1.5)
    iono_sat_sigma: float = 0.1
    pressure_sigma_hpa: float = 10.0
    temperature_sigma_k: float = 6.0
    humidity_range: tuple[float, float] = (0.3, 0.95)
    slip_rate_hz: float = 0.002
    #: |true pseudorange error| above which a masked satellite is labelled NLOS (paper Sec. II-B).
    label_threshold_m: float = 1.0
    noise: bool = True
    multipath: bool = True
    atmosphere_errors: bool = True

    def system_offset(self, system: NDArray[np.str_]) -> FloatArray:
        out = np.zeros(system.shape)
        for s, v in self.system_offset_db:
            out[system == s] = v
        return out


@dataclass(frozen=True)
class ClockParams:
    """Receiver clock: initial bias/drift spread and Allan-variance coefficients (TCXO)."""

    bias0_sigma_s: float = 3e-6
    drift0_sigma_sps: float = 2e-8
    h0: float = 2e-19
    h_m2: float = 2e-20


def cn0_los_dbhz(el_rad: FloatArray, p: SignalParams) -> FloatArray:
    """Line-of-sight C/N0 from elevation alone, dB-Hz, shape like ``el_rad``."""
    return p.cn0_horizon_dbhz + (p.cn0_zenith_dbhz - p.cn0_horizon_dbhz) * np.sqrt(np.clip(np.sin(el_rad), 0.0, 1.0))


def shadowing_loss_db(sat: NDArray[np.int64], epoch: NDArray[np.int64], el_rad: FloatArray, n_sat: int, n_epochs: int,
                      dt_s: float, p: SignalParams, rng: np.random.Generator) -> FloatArray:
    """Near-receiver shadowing loss (≥ 0 dB) of each candidate signal, shape ``(N,)``.

    ``sat``/``epoch`` index the candidates into ``n_sat`` satellites × ``n_epochs`` epochs
    ``dt_s`` apart; ``el_rad`` is each candidate's elevation. All zero when both shadowed
    shares are zero (no random numbers drawn then).
    """
    if p.shadow_share_horizon <= 0.0 and p.shadow_share_zenith <= 0.0:
        return np.zeros(len(sat))
    z = ar1_series(n_sat, n_epochs, dt_s, p.shadow_tau_s, 1.0, rng)[sat, epoch]
    w = ar1_series(n_sat, n_epochs, dt_s, p.shadow_tau_s, 1.0, rng)[sat, epoch]
    share = p.shadow_share_horizon + (p.shadow_share_zenith - p.shadow_share_horizon) * np.sin(np.clip(el_rad, 0.0, None))
    shadowed = z < ndtri(np.clip(share, 1e-9, 1.0 - 1e-9))
    return np.where(shadowed, np.maximum(1.0, p.shadow_depth_db + p.shadow_depth_sigma_db * w), 0.0)


def interference_gain_db(alpha: FloatArray, theta_rad: FloatArray) -> FloatArray:
    """C/N0 change of direct + one reflection (relative amplitude α), dB, shape ``(N,)``.

    ``theta_rad`` is ``(N,)`` for an instantaneous value, or ``(N, K)`` phases sampled over the
    estimator's averaging time: the power is averaged over them.
    """
    th = np.asarray(theta_rad)
    power = np.abs(1.0 + alpha * np.exp(1j * th)) ** 2
    if th.ndim == 2:
        power = power.mean(axis=1)
    return 10.0 * np.log10(power)


def code_multipath_m(alpha: FloatArray, delay_m: FloatArray, theta_rad: FloatArray, chip_m: FloatArray,
                     spacing_chip: float) -> FloatArray:
    """DLL code error for a direct signal plus one reflection (error envelope), m.

    ``alpha`` < 1 relative amplitude, ``delay_m`` ≥ 0 extra path, ``theta_rad`` relative carrier
    phase, ``chip_m`` chip length; coherent early-minus-late discriminator, infinite bandwidth.
    """
    x = delay_m / chip_m
    half = spacing_chip / 2.0
    env = np.where(x <= half, x, np.where(x <= 1.0 - half, half, np.clip((1.0 + half - x) / 2.0, 0.0, None)))
    c = np.cos(theta_rad)
    return alpha * env * chip_m * c / (1.0 + alpha * c)


def carrier_multipath_m(alpha: FloatArray, theta_rad: FloatArray, wavelength_m: FloatArray) -> FloatArray:
    """PLL phase error of direct + one reflection, m (at most λ/4 for α → 1)."""
    return np.arctan2(alpha * np.sin(theta_rad), 1.0 + alpha * np.cos(theta_rad)) / (2 * np.pi) * wavelength_m


def noise_scale(cn0_dbhz: FloatArray) -> FloatArray:
    """Thermal-noise σ relative to its value at 45 dB-Hz."""
    return 10.0 ** ((45.0 - cn0_dbhz) / 20.0)


def saastamoinen_met_m(lat_rad: FloatArray, h_m: FloatArray, el_rad: FloatArray, *, pressure_offset_hpa: float,
                       temperature_offset_k: float, rel_humidity: float) -> FloatArray:
    """Saastamoinen delay (RTKLIB ``tropmodel`` form) with the standard atmosphere shifted, m.

    With zero offsets and ``rel_humidity = 0.7`` this is exactly the receiver-side
    :func:`gnss_io.corrections.saastamoinen_delay_m`.
    """
    hgt = np.clip(h_m, 0.0, 1e4)
    pres = 1013.25 * (1.0 - 2.2557e-5 * hgt) ** 5.2568 + pressure_offset_hpa
    temp = 15.0 - 6.5e-3 * hgt + 273.16 + temperature_offset_k
    e = 6.108 * rel_humidity * np.exp((17.15 * temp - 4684.0) / (temp - 38.45))
    cos_z = np.cos(np.pi / 2.0 - el_rad)
    dry = 0.0022768 * pres / (1.0 - 0.00266 * np.cos(2.0 * lat_rad) - 0.00028 * hgt / 1e3) / cos_z
    wet = 0.002277 * (1255.0 / temp + 0.05) * e / cos_z
    return np.where(el_rad > 0, dry + wet, 0.0)


def simulate_clock(n: int, dt_s: float, p: ClockParams, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Receiver clock bias (s) and drift (s/s) at ``n`` epochs ``dt_s`` apart, shape ``(n,)`` each.

    Two-state model: drift is a random walk with spectral density ``q_d = 2π²·h−2``; bias is the
    trapezoid integral of the drift plus white frequency noise ``q_b = h0/2`` (Brown & Hwang).
    """
    q_b, q_d = p.h0 / 2.0, 2.0 * math.pi ** 2 * p.h_m2
    drift = p.drift0_sigma_sps * rng.standard_normal() + np.concatenate(
        [[0.0], np.cumsum(math.sqrt(q_d * dt_s) * rng.standard_normal(n - 1))])
    db = 0.5 * (drift[1:] + drift[:-1]) * dt_s + math.sqrt(q_b * dt_s) * rng.standard_normal(n - 1)
    bias = p.bias0_sigma_s * rng.standard_normal() + np.concatenate([[0.0], np.cumsum(db)])
    return bias, drift


def ar1_series(n_series: int, n: int, dt_s: float, tau_s: float, sigma: float, rng: np.random.Generator) -> FloatArray:
    """Stationary first-order Gauss-Markov series ``(n_series, n)`` with std ``sigma``."""
    phi = math.exp(-dt_s / tau_s)
    w = rng.standard_normal((n_series, n)) * sigma * math.sqrt(1 - phi * phi)
    w[:, 0] = sigma * rng.standard_normal(n_series)
    out = np.empty_like(w)
    out[:, 0] = w[:, 0]
    for k in range(1, n):  # over epochs, vectorised over satellites
        out[:, k] = phi * out[:, k - 1] + w[:, k]
    return out
