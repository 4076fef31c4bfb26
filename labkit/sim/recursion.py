"""First-order recursions of the sensor model, compiled: per batch of a few samples the call
overhead of a general filter routine would dominate the simulator's time."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _first_order(b, c, x, y0, out):
    prev = y0.copy()
    for k in range(x.shape[0]):
        for j in range(x.shape[1]):
            prev[j] = b * x[k, j] + c * prev[j]      # y_k = b x_k + c y_(k-1)
            out[k, j] = prev[j]


def first_order(b: float, c: float, x: np.ndarray, y_prev: np.ndarray) -> np.ndarray:
    """y_k = b x_k + c y_(k-1) along axis 0 of x (N, m), from y_(-1) = y_prev (m,)."""
    x = np.ascontiguousarray(x, dtype=float)
    out = np.empty_like(x)
    _first_order(float(b), float(c), x, np.ascontiguousarray(y_prev, dtype=float), out)
    return out
