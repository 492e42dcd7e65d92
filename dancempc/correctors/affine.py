"""The QP form's affine map ``out = J r + c`` as one compiled C call (``affine.c``).

The tick map (:class:`~dancempc.correctors.tickmap.TickMap`) ends at the form's data: ``q`` and
the bounds, affine in the reduced parameters ``r`` through a sparse ``J`` whose nonzeros grow
with the square of the horizon (the condensed gradient: every input sees every later stage's
reference; 3,177 nonzeros at N = 25, 35,127 at N = 100). CasADi's generated sparse product,
compiled with the rest of the map at ``-O1``, scatters them column by column (about 1.4 ns a
nonzero here); :class:`CompiledAffine` sums the rows of the same ``J`` four at a time (CSR, each
row's products in column order from 0.0, then ``+ c``: CasADi's own order for every row), so
its result is the same to the bit (``tests/test_affine.py``) at 0.6 ns a nonzero.
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from dancempc.jit import load_checked

__all__ = ["CompiledAffine"]

_SOURCE = Path(__file__).with_name("affine.c")
_FLAGS = ("-O2", "-ffp-contract=off")
"""No contraction into fused multiply-adds and no reassociation: CasADi's rounding."""


class _Args(ctypes.Structure):
    """``dmpc_affine`` (affine.c)."""

    _fields_ = [
        ("nrows", ctypes.c_int),
        ("rowptr", ctypes.c_void_p),
        ("col", ctypes.c_void_p),
        ("val", ctypes.c_void_p),
        ("x", ctypes.c_void_p),
        ("c", ctypes.c_void_p),
        ("out", ctypes.c_void_p),
    ]


def _library() -> ctypes.CDLL:
    dll = load_checked(
        "dancempc_affine",
        _SOURCE,
        _FLAGS,
        layout="dmpc_affine_layout",
        expected=(ctypes.sizeof(_Args), ctypes.sizeof(ctypes.c_int)),
    )
    dll.dmpc_affine_eval.restype = None
    dll.dmpc_affine_eval.argtypes = [ctypes.c_void_p]
    return dll


class CompiledAffine:
    """``out[:] = J @ x + c`` in place, one C call, CasADi's rounding (module docstring).

    Parameters
    ----------
    J
        (m, n) sparse matrix (any SciPy format; its explicit zeros are kept as nonzeros).
    c
        (m,) constant.
    x, out
        (n,) input and (m,) output arrays, C-contiguous float64, read and written in place at
        every call (they must outlive this object).

    Raises RuntimeError if the library cannot be built (no C compiler), ValueError on arrays
    of the wrong shape or type.
    """

    def __init__(self, J: sp.spmatrix | sp.sparray, c: np.ndarray, x: np.ndarray, out: np.ndarray):
        csr = sp.csr_matrix(J, copy=True)
        csr.sort_indices()
        m, n = csr.shape
        for name, arr, size in (("x", x, n), ("out", out, m)):
            if arr.dtype != np.float64 or not arr.flags.c_contiguous or arr.shape != (size,):
                raise ValueError(f"{name} must be a C-contiguous float64 array of shape ({size},)")
        self.rowptr = np.ascontiguousarray(csr.indptr, dtype=np.intc)
        self.col = np.ascontiguousarray(csr.indices, dtype=np.intc)
        self.val = np.ascontiguousarray(csr.data, dtype=np.float64)
        self.c = np.ascontiguousarray(c, dtype=np.float64).copy()
        if self.c.shape != (m,):
            raise ValueError(f"c must have shape ({m},), got {self.c.shape}")
        self.x, self.out = x, out
        self.nnz = int(self.val.size)
        dll = _library()
        self._dll = dll
        self._args = _Args(
            m,
            self.rowptr.ctypes.data,
            self.col.ctypes.data,
            self.val.ctypes.data,
            x.ctypes.data,
            self.c.ctypes.data,
            out.ctypes.data,
        )
        self.address = ctypes.addressof(self._args)
        """The address of the call's arguments (``dmpc_affine``), for a C caller."""
        self.function = ctypes.cast(dll.dmpc_affine_eval, ctypes.c_void_p).value
        """The address of ``dmpc_affine_eval``, for a C caller."""
        self._eval = dll.dmpc_affine_eval

    def __call__(self) -> None:
        """Evaluate ``out[:] = J @ x + c``."""
        self._eval(self.address)
