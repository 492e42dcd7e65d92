"""Exact zero-order-hold discretisation of a continuous linear system."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["zoh"]


def zoh(a_c: np.ndarray, b_c: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Discretise ``x' = a x + b u`` with ``u`` held over ``dt_s`` [s]; return ``(A_d, B_d)``.

    Uses the matrix exponential of the augmented matrix ``[[a, b], [0, 0]]``.
    """
    a_c = np.asarray(a_c, dtype=float)
    b_c = np.asarray(b_c, dtype=float)
    n, m = a_c.shape[0], b_c.shape[1]
    big = np.zeros((n + m, n + m))
    big[:n, :n] = a_c
    big[:n, n:] = b_c
    e = expm(big * dt_s)
    return e[:n, :n], e[:n, n:]
