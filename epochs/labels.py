"""NLOS labels matched to observations: the one rule (running, training, evaluation, labelling).

A label (``/labels/nlos``) matches an observation with the same satellite, the same signal (a
label with an empty signal applies to every signal of its satellite; a signal-specific label
wins over it) and the nearest label time within a tolerance (default :data:`LABEL_TOLERANCE_S`,
10 ms: well below the epoch interval of the logs in use, 0.1 s and more).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gnss_io.types import NlosLabels

__all__ = ["LABEL_TOLERANCE_S", "align_labels"]

#: Largest time difference (s) between a label and the observation it names.
LABEL_TOLERANCE_S = 0.01

FloatArray = NDArray[np.float64]


def align_labels(t_gps_s: NDArray, sat_id: NDArray, signal: NDArray, labels: NlosLabels | None, *,
                 tolerance_s: float = LABEL_TOLERANCE_S) -> tuple[NDArray[np.int8], FloatArray]:
    """NLOS label and labelled pseudorange error of every observation, ``(N,)`` each.

    A label matches an observation with the same satellite, the same signal (a label with
    an empty signal applies to every signal of its satellite; a signal-specific label wins
    over it) and a time within ``tolerance_s``. Unmatched observations get −1 / NaN.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    n = t.shape[0]
    nlos = np.full(n, -1, dtype=np.int8)
    err = np.full(n, np.nan)
    if labels is None or len(labels) == 0 or n == 0:
        return nlos, err
    # Only labels within the tolerance of the observations' time span can match: a part of a
    # long log (epochs.ahead) then sorts its own labels, not the whole log's.
    lab_t_all = np.asarray(labels.t_gps_s, dtype=np.float64)
    near = np.flatnonzero((lab_t_all >= t.min() - tolerance_s) & (lab_t_all <= t.max() + tolerance_s))
    lab_t = lab_t_all[near]
    sat = np.asarray(sat_id).astype("<U4")
    sig = np.asarray(signal).astype("<U4")
    lab_sat = labels.sat_id[near].astype("<U4")
    lab_sig = labels.signal[near].astype("<U4")
    # the time offset and span from all labels, as before the cut: the same keys, the same bits
    t0 = float(min(t.min(), lab_t_all.min()))
    span = float(max(t.max(), lab_t_all.max()) - t0) + 100.0 * max(tolerance_s, 1.0)
    for specific in (False, True):  # "any signal" labels first, so signal-specific ones win
        sel = (lab_sig != "") if specific else (lab_sig == "")
        if not sel.any():
            continue
        obs_name = np.char.add(np.char.add(sat, "|"), sig) if specific else sat
        lab_name = np.char.add(np.char.add(lab_sat[sel], "|"), lab_sig[sel]) if specific else lab_sat[sel]
        names, inv = np.unique(np.concatenate([obs_name, lab_name]), return_inverse=True)
        c_obs = inv[:n].astype(np.float64) * span + (t - t0)
        c_lab = inv[n:].astype(np.float64) * span + (lab_t[sel] - t0)
        order = np.argsort(c_lab, kind="stable")
        cl = c_lab[order]
        pos = np.searchsorted(cl, c_obs)
        lo = np.clip(pos - 1, 0, cl.size - 1)
        hi = np.clip(pos, 0, cl.size - 1)
        take_hi = np.abs(cl[hi] - c_obs) <= np.abs(c_obs - cl[lo])
        best = np.where(take_hi, hi, lo)
        hit = np.abs(cl[best] - c_obs) <= tolerance_s
        src = near[np.flatnonzero(sel)[order[best[hit]]]]
        nlos[hit] = labels.nlos[src]
        err[hit] = labels.pr_error_m[src]
    return nlos, err
