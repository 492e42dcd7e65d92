"""DAQP (dual active-set, exact) on the condensed dense QP, through ``daqp.Model``."""

from __future__ import annotations

import time

import daqp
import numpy as np

from dancempc.config import SolverConfig
from dancempc.correctors.backends.base import BIG, QpSolution
from dancempc.correctors.qp import MpcQp

__all__ = ["DaqpBackend"]

_STATUS = {
    1: "solved",
    2: "solved",  # optimal with soft constraints
    -1: "infeasible",
    -2: "error",  # cycling
    -3: "infeasible",  # unbounded
    -4: "max_iter",
    -5: "error",  # non-convex
    -6: "error",  # overdetermined initial active set
    -7: "time_limit",
}


class DaqpBackend:
    """The condensed QP: ``H`` factored once; per tick ``f`` and the bounds are updated.

    DAQP carries its active set over from one solve to the next (warm start). If ``A`` depends on
    the parameters (heading ``plan`` or a floor) it is updated too, which costs DAQP a
    re-factorisation of its LDP form (about 1 ms at N = 25): use heading ``frozen`` for speed.
    The variable bounds go first in DAQP's bound vectors (its simple bounds).
    """

    name = "daqp"

    def __init__(self, qp: MpcQp, solver: SolverConfig) -> None:
        self.qp = qp
        self.form = f = qp.dense
        self.iter_limit = solver.daqp_iter_limit
        self._H = np.ascontiguousarray(f.H.toarray())
        self._A = np.ascontiguousarray(f.A_dense())
        n = f.n
        self._bu = np.concatenate([f.ubz, f.u])
        self._bl = np.concatenate([f.lbz, f.l])
        np.clip(self._bu, -BIG, BIG, out=self._bu)
        np.clip(self._bl, -BIG, BIG, out=self._bl)
        self._n = n
        self._setup()

    def _setup(self) -> None:
        f = self.form
        self._model = daqp.Model()
        flag = self._model.setup(self._H, f.q.copy(), self._A, self._bu, self._bl)
        if isinstance(flag, tuple):
            flag = flag[0]
        if flag < 0:
            raise RuntimeError(f"DAQP setup failed with exit flag {flag}")
        self._model.settings = {"iter_limit": int(self.iter_limit)}

    def reset(self) -> None:
        """Forget the warm start (a fresh DAQP workspace)."""
        self._setup()

    def solve(self, p: np.ndarray) -> QpSolution:
        """Update ``f``, the bounds (and ``A`` if it varies) to parameters ``p``, solve."""
        t0 = time.perf_counter()
        f = self.form
        f.evaluate(p)
        n = self._n
        self._bu[n:] = f.u
        self._bl[n:] = f.l  # infinite bounds arrive as +-1e30, DAQP's infinity
        if f.A_varies:
            self._A[f._A_rows, f._A_cols] = f.A_nz
            self._model.update(f=f.q, A=self._A, bupper=self._bu, blower=self._bl)
        else:
            self._model.update(f=f.q, bupper=self._bu, blower=self._bl)
        x, _fval, exitflag, info = self._model.solve()
        elapsed = time.perf_counter() - t0
        status = _STATUS.get(int(exitflag), "error")
        z = np.asarray(x, dtype=float)
        found = status == "solved" and bool(np.all(np.isfinite(z)))
        if not found:
            z = np.full(f.n, np.nan)
            if status != "max_iter":
                self._setup()  # a failed workspace is not a good warm start
        return QpSolution(
            found=found,
            z=z,
            inputs=self.qp.dense_inputs(z),
            status=status,
            iterations=int(info.get("iterations", 0)),
            solve_time_s=elapsed,
            raw_status=f"exitflag {int(exitflag)}",
        )
