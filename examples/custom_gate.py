"""A gate of one's own: exclude observations whose C/N0 is low for their elevation (docs/python_api.md).

Run it from the repository root (the plugin's module must be importable: the current
directory or ``PYTHONPATH``)::

    fgo-run --gate examples.custom_gate:MyGate LOG.mcap --out out/mine
    fgo-run --gate examples.custom_gate:MyGate --gate-arg zenith_min_cn0_dbhz=40 LOG.mcap --out out/mine
    fgo-compare LOG.mcap --gates passthrough,examples.custom_gate:MyGate --out out/cmp
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from gate.base import GateDecision, GateEpoch, PredictedState


class MyGate:
    """Exclude an observation when C/N0 < a threshold rising linearly in sin(elevation).

    A line-of-sight signal is ~10 dB stronger at zenith than near the horizon (antenna gain),
    while a reflected one loses several dB more, so one fixed C/N0 mask either keeps weak
    NLOS signals overhead or drops healthy low ones. p_nlos = logistic((threshold − C/N0) /
    ``scale_db``): 0.5 at the threshold. Without a C/N0 the observation is kept (p_nlos NaN).
    """

    name = "cn0_elevation"  # shown in summaries, tables and the Rerun recording
    window_s = 0.0          # no past epochs needed
    needs_labels = False

    def __init__(self, *, horizon_min_cn0_dbhz: float = 25.0, zenith_min_cn0_dbhz: float = 37.0,
                 scale_db: float = 2.0):
        self.horizon_min_cn0_dbhz = horizon_min_cn0_dbhz
        self.zenith_min_cn0_dbhz = zenith_min_cn0_dbhz
        self.scale_db = scale_db

    def threshold_dbhz(self, el_rad: np.ndarray) -> np.ndarray:
        """C/N0 threshold (dB-Hz) at elevations ``el_rad`` (rad), shape of ``el_rad``."""
        s = np.clip(np.sin(el_rad), 0.0, 1.0)
        return self.horizon_min_cn0_dbhz + (self.zenith_min_cn0_dbhz - self.horizon_min_cn0_dbhz) * s

    def decide(self, epoch: GateEpoch, window: Sequence[GateEpoch], predicted: PredictedState) -> GateDecision:
        margin_db = epoch.cn0_dbhz - self.threshold_dbhz(epoch.el_rad)
        p_nlos = 1.0 / (1.0 + np.exp(margin_db / self.scale_db))  # NaN C/N0 -> NaN
        return GateDecision(keep=~(margin_db < 0.0), p_nlos=p_nlos)
