"""Row-wise norms, dot and cross products of 3-vectors (arrays ``(..., 3)``), with numpy's rounding.

``np.linalg.norm(x, axis=-1)`` and ``np.sum(a * b, axis=-1)`` reduce three numbers through
numpy's general reduction machinery, ~5 µs of set-up per call on the ~30-row arrays of one
epoch: several times the arithmetic. Reducing three elements, numpy adds them in order,
``(x0 + x1) + x2``; these functions write that sum out per column, so they give the same bits
(``tests/test_vec3.py``) at a third of the cost. The cross products are np.cross's products and
differences without its axis handling (~20 µs for two vectors, ~60 µs for rows).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["cross3", "cross_rows", "dot3", "norm3"]


def dot3(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.sum(a * b, axis=-1)`` for ``(..., 3)`` arrays (broadcast against each other)."""
    return (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) + a[..., 2] * b[..., 2]


def norm3(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``np.linalg.norm(x, axis=-1)`` for a ``(..., 3)`` array."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return np.sqrt((x0 * x0 + x1 * x1) + x2 * x2)


def cross3(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """a × b for two 3-vectors."""
    a0, a1, a2 = a.tolist()
    b0, b1, b2 = b.tolist()
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def cross_rows(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """a × b for rows ``a`` (n, 3) and one vector ``b`` (3,)."""
    b0, b1, b2 = b.tolist()
    out = np.empty_like(a)
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    np.subtract(a1 * b2, a2 * b1, out=out[:, 0])
    np.subtract(a2 * b0, a0 * b2, out=out[:, 1])
    np.subtract(a0 * b1, a1 * b0, out=out[:, 2])
    return out
