"""Row-wise norms and dot products of 3-vectors (arrays ``(..., 3)``), with numpy's rounding.

``np.linalg.norm(x, axis=-1)`` and ``np.sum(a * b, axis=-1)`` reduce three numbers through
numpy's general reduction machinery, ~5 µs of set-up per call on the ~30-row arrays of one
epoch: several times the arithmetic. Reducing three elements, numpy adds them in order,
``(x0 + x1) + x2``; these functions write that sum out per column, so they give the same bits
(``tests/test_vec3.py``) at a third of the cost.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["dot3", "norm3"]


def dot3(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.sum(a * b, axis=-1)`` for ``(..., 3)`` arrays (broadcast against each other)."""
    return (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) + a[..., 2] * b[..., 2]


def norm3(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.norm(x, axis=-1)`` for a ``(..., 3)`` array."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return np.sqrt((x0 * x0 + x1 * x1) + x2 * x2)
