"""Linear interpolation of sampled rows in time (IMU samples, reference trajectories), clamped.

One definition for every time series the toolkit interpolates row-wise: the smoother's IMU
measurements between samples and the reference position at an estimate's time. Values are
clamped to the first and last sample outside the sampled span (callers that need NaN there,
e.g. the horizontal error, mask with the bracket they get from :func:`bracket`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["bracket", "lerp_rows", "interp_rows"]


def bracket(t_s: NDArray, tq_s: NDArray) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """The samples around each query time and the fraction of the way between them.

    Parameters
    ----------
    t_s : (N,) sample times, increasing (any time unit, the same as ``tq_s``).
    tq_s : (Q,) query times.

    Returns
    -------
    j : (Q,) index of the later sample of the bracketing pair ``(j - 1, j)``, in ``1 .. N-1``
        (0 when N == 1).
    frac : (Q,) ``(tq - t[j-1]) / (t[j] - t[j-1])`` clamped to ``[0, 1]`` (0 on a zero-length pair).
    """
    j = np.clip(np.searchsorted(t_s, tq_s), 1, t_s.shape[0] - 1)
    t_lo, t_hi = t_s[j - 1], t_s[j]
    frac = np.clip((tq_s - t_lo) / np.where(t_hi > t_lo, t_hi - t_lo, 1.0), 0.0, 1.0)
    return j, frac


def lerp_rows(values: NDArray, j: NDArray[np.intp], frac: NDArray[np.float64]) -> NDArray[np.float64]:
    """(Q, k) rows of ``values`` (N, k) interpolated at a :func:`bracket` result."""
    return values[j - 1] + frac[:, None] * (values[j] - values[j - 1])


def interp_rows(t_s: NDArray, values: NDArray, tq_s: NDArray) -> NDArray[np.float64]:
    """(Q, k) rows of ``values`` (N, k), sampled at ``t_s`` (N,), linearly interpolated at
    ``tq_s`` (Q,); clamped to the end samples outside ``t_s`` (one sample: that sample everywhere)."""
    return lerp_rows(values, *bracket(t_s, tq_s))
