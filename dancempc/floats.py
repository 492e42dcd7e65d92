"""Checks and reductions of small float vectors on Python floats.

The control tick runs these on three to a few dozen numbers, where NumPy's per-call cost
(~1-3 us) is most of the time (issue 13). Each gives its NumPy form's value exactly
(tests/test_tick_fastpaths.py).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["all_finite", "all_finite_list", "peak_abs"]


def all_finite_list(values: list[float]) -> bool:
    """Every value finite (a Python loop: faster than NumPy for a few numbers)."""
    isfinite = math.isfinite
    for v in values:
        if not isfinite(v):
            return False
    return True


def all_finite(a: np.ndarray) -> bool:
    """Every entry of a float array finite: ``np.isfinite(a).all()``, a few numbers by a loop."""
    if a.size <= 8:
        return all_finite_list(a.ravel().tolist())
    return bool(np.isfinite(a).all())


def peak_abs(a: np.ndarray) -> float:
    """``float(np.abs(a).max())`` of a non-empty float array (NaN if any entry is NaN)."""
    values = a.ravel().tolist()
    if all_finite_list(values):
        return max(map(abs, values))
    return float(np.abs(a).max())
