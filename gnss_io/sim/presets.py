"""Named scenario presets of ``fgo-sim``: a city, a driving style and a receiver.

The NLOS fractions quoted are measured (docs/simulator.md, ``benchmarks/bench_sim.py
--nlos-table``); ``urban`` is tuned to the ≈ 19 % NLOS of the paper's Aachen set and
``deep_urban`` to the ≈ 39 % of its Hong Kong set. The city presets shadow signals near the
receiver (street trees, vehicles; ``gnss_io.sim.signal``): tuned so that line-of-sight C/N0
in the city is as weak as the smartLoc Berlin drive's (LOS mean 42.6 dB-Hz) and C/N0 alone
no longer separates LOS from NLOS (ROC AUC 0.96 urban, 0.89 deep_urban; 0.87 on Berlin).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from plumbing.errors import InputError
from gnss_io.sim.city import CityParams
from gnss_io.sim.signal import SignalParams
from gnss_io.sim.trajectory import DriveParams

__all__ = ["Preset", "PRESETS", "get_preset"]


@dataclass(frozen=True)
class Preset:
    """A named scenario: city generator, driving style, signal model and a one-line summary."""

    name: str
    summary: str
    city: CityParams
    drive: DriveParams
    signal: SignalParams = field(default_factory=SignalParams)


def _shadowed(share_horizon: float, share_zenith: float, depth_db: float) -> SignalParams:
    return replace(SignalParams(), shadow_share_horizon=share_horizon, shadow_share_zenith=share_zenith,
                   shadow_depth_db=depth_db)


PRESETS: dict[str, Preset] = {
    "open_sky": Preset(
        "open_sky",
        "no buildings: a road grid in open fields; every satellite above 5° is line of sight "
        "(0 % NLOS). A reference for the estimator.",
        CityParams(buildings=False),
        DriveParams(cruise_mps=(10.0, 16.0), stop_probability=0.1),
    ),
    "suburban": Preset(
        "suburban",
        "detached 1–3 storey houses with front gardens along 20–30 m wide streets, gaps between "
        "houses (a few % NLOS, mostly low satellites).",
        CityParams(block_m=(70.0, 110.0), street_width_m=(20.0, 30.0), lot_m=(14.0, 24.0), density=0.6,
                   setback_m=(3.0, 8.0), gap_m=(3.0, 8.0), height_median_m=7.5, height_log_sigma=0.25,
                   height_range_m=(4.0, 14.0)),
        DriveParams(cruise_mps=(9.0, 14.0), stop_probability=0.15),
        _shadowed(0.4, 0.1, 8.0),
    ),
    "urban": Preset(
        "urban",
        "European city centre: perimeter blocks of 3–5 storeys (median 11 m) on 70 % of the lots, "
        "18–28 m streets (≈ 20 % NLOS, like the paper's Aachen data).",
        CityParams(block_m=(70.0, 110.0), street_width_m=(18.0, 28.0), lot_m=(15.0, 35.0), density=0.7,
                   setback_m=(0.0, 1.5), gap_m=(0.0, 2.0), height_median_m=11.0, height_log_sigma=0.3,
                   height_range_m=(6.0, 45.0)),
        DriveParams(cruise_mps=(7.0, 13.0), stop_probability=0.3),
        _shadowed(0.5, 0.1, 8.0),
    ),
    "deep_urban": Preset(
        "deep_urban",
        "high-rise district: dense 5–30 storey towers (median 30 m, up to 150 m) on 16–24 m "
        "streets (≈ 40 % NLOS, like the paper's Hong Kong data).",
        CityParams(block_m=(60.0, 90.0), street_width_m=(16.0, 24.0), lot_m=(18.0, 35.0), density=0.95,
                   setback_m=(0.0, 1.0), gap_m=(0.0, 1.5), height_median_m=30.0, height_log_sigma=0.45,
                   height_range_m=(12.0, 150.0)),
        DriveParams(cruise_mps=(5.0, 11.0), stop_probability=0.4),
        # buses, lorries and overhead signs in narrow streets: more and deeper shadows
        _shadowed(0.6, 0.2, 10.0),
    ),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; :class:`InputError` naming the choices otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown preset {name!r}: choose one of {', '.join(PRESETS)}") from None
