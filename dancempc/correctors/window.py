"""The MPC's reference window (pose and velocity at the tick and its N stages) in one C call.

:meth:`dancempc.reference.Reference.window` evaluates the routine's clamped cubic spline and its
derivative at the ``N + 1`` times ``t + k dt`` with NumPy: an interval search, four gathers and
the power sums on (N + 1, 6) arrays, about 20 us of a 130 us step. :class:`CompiledWindow` does
the same arithmetic in the same order in C (``sum_m c_m s**m``, the powers by repeated
multiplication; ``-ffp-contract=off``: no fused multiply-adds) and writes the results straight
into the caller's arrays (the tick map's raw input), so the values are the NumPy path's bytes:
tests/test_window.py checks that at tolerance 0, also outside the routine (clipped times, zero
velocity) and for NaN times.

The kernel is compiled once with the system C compiler and cached like the tick map
(:func:`dancempc.jit.compile_source`); without a compiler the corrector uses
:meth:`Reference.window` (the same numbers).
"""

from __future__ import annotations

import ctypes

import numpy as np

from dancempc.jit import compile_source
from dancempc.reference import Reference

__all__ = ["CompiledWindow"]

_SOURCE = r"""
#include <stddef.h>
/* dancempc: the reference window (Reference.window), the same arithmetic as its NumPy path. */
void dmpc_window(const double *t0, const double *offsets, int n, double t_end,
                 const double *inner, int n_inner, const double *left,
                 const double *powers, int k, int n_intervals,
                 double *pose, double *vel)
{
    for (int j = 0; j < n; ++j) {
        double t = *t0 + offsets[j];
        int inside = (t >= 0.0) && (t <= t_end);
        double tc = t;
        if (!inside) { /* np.clip(t, 0, t_end): NaN stays NaN */
            if (t < 0.0) tc = 0.0;
            else if (t > t_end) tc = t_end;
        }
        /* np.searchsorted(inner, tc, side="right"); NaN sorts last */
        int i;
        if (tc != tc) {
            i = n_inner;
        } else {
            int lo = 0, hi = n_inner;
            while (lo < hi) {
                int mid = lo + (hi - lo) / 2;
                if (inner[mid] <= tc) lo = mid + 1; else hi = mid;
            }
            i = lo;
        }
        double s = tc - left[i];
        double out[6];
        const double *c0 = powers + (size_t)i * 6;
        for (int col = 0; col < 6; ++col) out[col] = c0[col] + 0.0;
        double z = s;
        for (int m = 1; m < k; ++m) {
            const double *cm = powers + ((size_t)m * n_intervals + i) * 6;
            for (int col = 0; col < 6; ++col) out[col] = out[col] + cm[col] * z;
            if (m + 1 < k) z = z * s;
        }
        for (int col = 0; col < 3; ++col) {
            pose[3 * j + col] = out[col];
            /* outside the routine: velocity * 0 (NumPy's gate: NaN stays NaN, -0 for < 0) */
            vel[3 * j + col] = inside ? out[3 + col] : out[3 + col] * 0.0;
        }
    }
}

/* The same with its arguments in one struct: a ctypes call costs ~0.25 us per argument. */
typedef struct {
    const double *t0, *offsets;
    int n;
    double t_end;
    const double *inner;
    int n_inner;
    const double *left, *powers;
    int k, n_intervals;
    double *pose, *vel;
} dmpc_window_args;

void dmpc_window_packed(const dmpc_window_args *a)
{
    dmpc_window(a->t0, a->offsets, a->n, a->t_end, a->inner, a->n_inner, a->left, a->powers,
                a->k, a->n_intervals, a->pose, a->vel);
}
"""


class _WindowArgs(ctypes.Structure):
    """``dmpc_window_args``: the arguments of ``dmpc_window`` in its order."""

    _fields_ = [
        ("t0", ctypes.c_void_p),
        ("offsets", ctypes.c_void_p),
        ("n", ctypes.c_int),
        ("t_end", ctypes.c_double),
        ("inner", ctypes.c_void_p),
        ("n_inner", ctypes.c_int),
        ("left", ctypes.c_void_p),
        ("powers", ctypes.c_void_p),
        ("k", ctypes.c_int),
        ("n_intervals", ctypes.c_int),
        ("pose", ctypes.c_void_p),
        ("vel", ctypes.c_void_p),
    ]


_FLAGS = ("-O2", "-ffp-contract=off", "-fno-fast-math")


class CompiledWindow:
    """``reference.window(t + offsets)`` written into ``pose`` and ``vel`` by one C call.

    Parameters
    ----------
    reference
        dancempc's :class:`~dancempc.reference.Reference` (its spline's window coefficients).
    offsets
        (n,) times relative to the tick [s] (0 and the stages' ``k dt``).
    pose, vel
        (n, 3) C-contiguous float64 arrays (or views) that receive the window; they are kept
        alive by this object and written at every call.

    Raises RuntimeError if the kernel cannot be compiled (no compiler, unwritable cache).
    """

    def __init__(
        self, reference: Reference, offsets: np.ndarray, pose: np.ndarray, vel: np.ndarray
    ) -> None:
        n = int(np.asarray(offsets).shape[0])
        for name, arr in (("pose", pose), ("vel", vel)):
            if arr.shape != (n, 3) or arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise ValueError(f"{name} must be a C-contiguous ({n}, 3) float64 array")
        lib = compile_source("dancempc_window", _SOURCE, _FLAGS)
        dll = ctypes.CDLL(str(lib))
        fn = dll.dmpc_window_packed
        fn.restype = None
        fn.argtypes = [ctypes.c_void_p]
        self._dll = dll
        self._fn = fn
        spline = reference._spline
        powers = np.ascontiguousarray(np.stack(reference._window_powers), dtype=float)
        k, n_intervals, cols = powers.shape
        assert cols == 6
        self.t0 = np.zeros(1)
        """The tick's time [s]; :meth:`__call__` writes it."""
        self.offsets = np.ascontiguousarray(offsets, dtype=float)
        self.pose, self.vel = pose, vel
        inner = np.ascontiguousarray(spline._inner, dtype=float)
        left = np.ascontiguousarray(spline._left, dtype=float)
        self._keep = (powers, inner, left)
        self._args = _WindowArgs(
            self.t0.ctypes.data,
            self.offsets.ctypes.data,
            n,
            reference.duration_s,
            inner.ctypes.data,
            inner.size,
            left.ctypes.data,
            powers.ctypes.data,
            k,
            n_intervals,
            pose.ctypes.data,
            vel.ctypes.data,
        )
        self._address = ctypes.addressof(self._args)

    def __call__(self, t_s: float) -> None:
        """Evaluate the window of the tick at music time ``t_s`` [s] into ``pose``, ``vel``."""
        self.t0[0] = t_s
        self._fn(self._address)
