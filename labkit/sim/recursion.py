"""First-order recursions of the sensor model, y_k = b x_k + c y_(k-1), for the few samples a
simulator produces per step: as block matrix products (numpy only), because a general filter
routine's call overhead, or a compiler's import time, would dominate the simulator's work."""
from __future__ import annotations

import functools

import numpy as np

_BLOCK = 32


@functools.lru_cache(maxsize=64)
def _operators(b: float, c: float) -> tuple[np.ndarray, np.ndarray]:
    """T[k, j] = b c^(k-j) for j <= k (the response to the inputs of a block) and
    p[k] = c^(k+1) (the decay of the state before it); 0 <= c <= 1, so nothing grows."""
    k = np.arange(_BLOCK)
    lag = k[:, None] - k[None, :]
    t = np.where(lag >= 0, b * np.power(c, np.maximum(lag, 0)), 0.0)
    return t, np.power(c, k + 1.0)


def first_order(b: float, c: float, x: np.ndarray, y_prev: np.ndarray) -> np.ndarray:
    """y_k = b x_k + c y_(k-1) along axis 0 of x (N, m), from y_(-1) = y_prev (m,)."""
    if not 0.0 <= c <= 1.0:
        raise ValueError(f"first_order: c = {c} outside [0, 1]")
    x = np.asarray(x, dtype=float)
    t, p = _operators(float(b), float(c))
    out = np.empty_like(x)
    y = np.asarray(y_prev, dtype=float)
    for i in range(0, len(x), _BLOCK):
        xb = x[i:i + _BLOCK]
        n = len(xb)
        out[i:i + n] = t[:n, :n] @ xb + p[:n, None] * y      # y = T x + c^(k+1) y_prev
        y = out[i + n - 1]
    return out
