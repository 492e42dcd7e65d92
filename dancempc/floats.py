"""Checks and reductions of small float vectors on Python floats.

The control tick runs these on three to a few dozen numbers, where NumPy's per-call cost
(~1-3 us) is most of the time (issue 13). Each gives its NumPy form's value exactly
(tests/test_tick_fastpaths.py).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "FLOAT64",
    "all_finite",
    "all_finite_list",
    "parabolic_peak",
    "peak_abs",
    "peak_abs_list",
    "three_floats",
]


FLOAT64 = np.dtype(np.float64)
"""The native float64 dtype: ``a.dtype is FLOAT64`` is ``a.dtype == np.float64`` for every
native-order array, at a fifth of its cost (a non-native one takes a general path)."""


def three_floats(v: Any) -> tuple[float, float, float]:
    """``(float(v[0]), float(v[1]), float(v[2]))``; a float64 array's ``tolist`` (usually)."""
    if type(v) is np.ndarray and v.dtype is FLOAT64 and v.shape == (3,):
        x, y, z = v.tolist()
        return x, y, z
    return float(v[0]), float(v[1]), float(v[2])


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
    return peak_abs_list(a.ravel().tolist())


def peak_abs_list(values: list[float]) -> float:
    """:func:`peak_abs` of the array of a non-empty list of floats."""
    if all_finite_list(values):
        return max(map(abs, values))
    return float(np.abs(np.array(values)).max())


def parabolic_peak(corr: np.ndarray) -> tuple[int, float]:
    """The peak of ``corr`` at ``j + shift``: the index of its largest value, then a fraction.

    ``shift`` comes from the parabola through the peak and its two neighbours; it is 0.0 at an
    end, next to a non-finite value, or where the three are not curved down.
    """
    j = int(np.argmax(corr))
    shift = 0.0
    if 0 < j < len(corr) - 1 and np.all(np.isfinite(corr[j - 1 : j + 2])):
        c0, c1, c2 = corr[j - 1], corr[j], corr[j + 1]
        curvature = c0 - 2.0 * c1 + c2
        if curvature < 0.0:
            shift = 0.5 * (c0 - c2) / curvature
    return j, shift
