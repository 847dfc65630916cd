"""Signals: carrier frequencies per constellation and band, and the signal used for single-frequency work.

Signals are named by RINEX 3 observation codes without the type letter: band digit +
tracking attribute (``1C`` = L1 C/A, ``2I`` = BeiDou B1I, ``7Q`` = E5b-Q ...).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["carrier_frequency_hz", "applies_broadcast_group_delay", "GLONASS_L1_BASE_HZ", "GLONASS_L1_STEP_HZ", "PRIMARY_SIGNALS", "primary_signal_mask"]

GLONASS_L1_BASE_HZ = 1602.0e6
GLONASS_L1_STEP_HZ = 0.5625e6
GLONASS_L2_BASE_HZ = 1246.0e6
GLONASS_L2_STEP_HZ = 0.4375e6

# (system letter, band digit) -> carrier frequency in Hz (CDMA signals)
_BAND_FREQ_HZ = {
    ("G", "1"): 1575.42e6, ("G", "2"): 1227.60e6, ("G", "5"): 1176.45e6,
    ("J", "1"): 1575.42e6, ("J", "2"): 1227.60e6, ("J", "5"): 1176.45e6, ("J", "6"): 1278.75e6,
    ("E", "1"): 1575.42e6, ("E", "5"): 1176.45e6, ("E", "7"): 1207.14e6, ("E", "8"): 1191.795e6,
    ("E", "6"): 1278.75e6,
    ("C", "2"): 1561.098e6, ("C", "1"): 1575.42e6, ("C", "7"): 1207.14e6, ("C", "6"): 1268.52e6,
    ("C", "5"): 1176.45e6, ("C", "8"): 1191.795e6,
    ("S", "1"): 1575.42e6, ("S", "5"): 1176.45e6,
    ("I", "5"): 1176.45e6, ("I", "9"): 2492.028e6,
    ("R", "3"): 1202.025e6, ("R", "4"): 1600.995e6, ("R", "6"): 1248.06e6,
}

#: Signal preferred per constellation for single-frequency positioning, best first.
PRIMARY_SIGNALS = {
    "G": ("1C",), "J": ("1C",), "R": ("1C",), "S": ("1C",),
    "E": ("1C", "1X", "1B"), "C": ("2I", "1I", "6I"),
}

#: Signals whose pseudorange the broadcast clock refers to without a group-delay term. The
#: BeiDou D1/D2 clock is defined on B3I (BDS-SIS-ICD-B3I §5.2.4.10), so B3I users do not apply
#: TGD1, while B1I users do. Everything else single-frequency applies the broadcast TGD/BGD.
_NO_GROUP_DELAY = {("C", "6I")}


def carrier_frequency_hz(sat_id: NDArray[np.str_], signal: NDArray[np.str_],
                         glonass_slot: NDArray[np.int_] | None = None) -> NDArray[np.float64]:
    """Carrier frequency of each (satellite, signal), shape ``(N,)``; NaN where unknown.

    ``glonass_slot`` is the FDMA channel number k (−7…+6) per row, needed for GLONASS
    bands 1 and 2 (NaN is returned for GLONASS rows without it).
    """
    sat_id = np.asarray(sat_id)
    signal = np.asarray(signal)
    system = sat_id.astype("<U1")
    band = signal.astype("<U1")
    out = np.full(sat_id.shape, np.nan)
    for (sys_letter, band_digit), f in _BAND_FREQ_HZ.items():
        out[(system == sys_letter) & (band == band_digit)] = f
    if glonass_slot is not None:
        k = np.asarray(glonass_slot, dtype=np.float64)
        glo = system == "R"
        out = np.where(glo & (band == "1"), GLONASS_L1_BASE_HZ + k * GLONASS_L1_STEP_HZ, out)
        out = np.where(glo & (band == "2"), GLONASS_L2_BASE_HZ + k * GLONASS_L2_STEP_HZ, out)
    return out


def primary_signal_mask(sat_id: NDArray[np.str_], signal: NDArray[np.str_],
                        epoch_index: NDArray[np.int_]) -> NDArray[np.bool_]:
    """True for the one preferred signal of each satellite in each epoch, shape ``(N,)``."""
    sat_id = np.asarray(sat_id)
    signal = np.asarray(signal)
    system = sat_id.astype("<U1")
    rank = np.full(sat_id.shape, 99, dtype=np.int64)
    for sys_letter, prefs in PRIMARY_SIGNALS.items():
        for r, code in enumerate(prefs):
            rank[(system == sys_letter) & (signal == code) & (rank == 99)] = r
    candidate = rank < 99
    # Among candidates, keep the best rank per (epoch, satellite): sort by key then rank.
    idx = np.flatnonzero(candidate)
    if idx.size == 0:
        return candidate
    order = np.lexsort((rank[idx], sat_id[idx], epoch_index[idx]))
    s = idx[order]
    first = np.ones(s.size, dtype=bool)
    first[1:] = (epoch_index[s][1:] != epoch_index[s][:-1]) | (sat_id[s][1:] != sat_id[s][:-1])
    mask = np.zeros(sat_id.shape, dtype=bool)
    mask[s[first]] = True
    return mask


def applies_broadcast_group_delay(sat_id: NDArray[np.str_], signal: NDArray[np.str_]) -> NDArray[np.bool_]:
    """True where the broadcast group delay (GPS TGD, Galileo BGD, BeiDou TGD1) applies, (N,)."""
    system = np.asarray(sat_id).astype("<U1")
    signal = np.asarray(signal)
    out = np.ones(system.shape, dtype=bool)
    for sys_letter, code in _NO_GROUP_DELAY:
        out[(system == sys_letter) & (signal == code)] = False
    return out
