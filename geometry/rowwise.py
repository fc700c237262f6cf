"""Reductions along the short axis of (k, 3) and (k, 2) arrays: numpy's bits, written per column for speed.

numpy reduces along a short axis (an (n, 3) array's rows, an (n, 2) array's
columns) one row at a time, 10-40x slower than the same sums and extrema
written per column; these give the same bits as the numpy calls they name.
"""

from __future__ import annotations

import numpy as np


def row_norms(x: np.ndarray) -> np.ndarray:
    """(k,) float64 Euclidean norms of the rows of `x` (k, 3): the bits of ``np.linalg.norm(x, axis=1)``."""
    return np.sqrt(x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1] + x[:, 2] * x[:, 2])


def rows_all(mask: np.ndarray) -> np.ndarray:
    """(k,) bool: every entry of each row of `mask` (k, 3) bool is set (``mask.all(axis=1)``)."""
    return mask[:, 0] & mask[:, 1] & mask[:, 2]


def column_min(x: np.ndarray) -> np.ndarray:
    """(d,) smallest entry of each column of `x` (k, d) (``x.min(axis=0)``)."""
    return np.array([x[:, j].min() for j in range(x.shape[1])])


def column_max(x: np.ndarray) -> np.ndarray:
    """(d,) largest entry of each column of `x` (k, d) (``x.max(axis=0)``)."""
    return np.array([x[:, j].max() for j in range(x.shape[1])])
