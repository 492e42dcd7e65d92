"""OSQP called directly: set up once, then per tick ``update(q, l, u[, Ax])``, warm start, solve."""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from dancempc.config import OsqpSettings, SolverConfig
from dancempc.correctors.backends.base import BIG, QpSolution
from dancempc.correctors.qp import MpcQp

__all__ = ["OsqpBackend", "osqp_settings"]

_STATUS = {
    1: "solved",
    2: "solved_inaccurate",
    3: "infeasible",
    4: "infeasible",
    5: "infeasible",
    6: "infeasible",
    7: "max_iter",
    8: "time_limit",
}


def osqp_settings(settings: OsqpSettings) -> dict[str, object]:
    """Map the config's OSQP settings to ``osqp.OSQP.setup`` keywords (osqp >= 1.0 names)."""
    return {
        "eps_abs": settings.eps_abs,
        "eps_rel": settings.eps_rel,
        "max_iter": settings.max_iter,
        "time_limit": settings.time_limit if settings.time_limit > 0.0 else 1e10,
        "rho": settings.rho,
        "adaptive_rho": settings.adaptive_rho,
        "polishing": settings.polish,
        "polish_refine_iter": settings.polish_refine_iter,
        "warm_starting": settings.warm_start,
        "scaling": settings.scaling,
        "check_termination": settings.check_termination,
        "sigma": settings.sigma,
        "alpha": settings.alpha,
        "verbose": False,
    }


class OsqpBackend:
    """The sparse form solved by OSQP's own Python API.

    The variable bounds (slacks >= 0) become identity rows appended to ``A``. When ``A`` depends
    on the parameters (heading linearisation ``plan`` or a floor), its nonzeros are updated each
    tick (OSQP then refactors its KKT matrix); otherwise only ``q``, ``l`` and ``u`` change.
    """

    name = "osqp"

    def __init__(self, qp: MpcQp, solver: SolverConfig) -> None:
        self.qp = qp
        self.form = f = qp.sparse
        self.settings = solver.osqp
        bounded = np.flatnonzero(np.isfinite(f.lbz) | np.isfinite(f.ubz))
        self._bounded = bounded
        n_b = bounded.size
        E = sp.csc_matrix((np.ones(n_b), (np.arange(n_b), bounded)), shape=(n_b, f.n))
        # map A's nonzeros (CasADi order) into the stacked CSC matrix with a marker
        A0 = f.A_csc()
        marker = A0.copy()
        marker.data = np.arange(1, A0.nnz + 1, dtype=float)
        stacked = sp.vstack([marker, -E], format="csc")
        stacked.sort_indices()
        is_a = stacked.data > 0
        self._ax_pos = np.flatnonzero(is_a)
        self._ax_src = (stacked.data[is_a] - 1).astype(int)
        self._ax = np.where(stacked.data > 0, 0.0, 1.0)
        self._ax[self._ax_pos] = f.A_nz[self._ax_src]
        # OSQP may drop explicit zeros; keep every structural nonzero
        data = self._ax.copy()
        data[data == 0.0] = 1e-300
        A_full = sp.csc_matrix((data, stacked.indices, stacked.indptr), shape=stacked.shape)
        self._l = np.concatenate([f.l, f.lbz[bounded]])
        self._u = np.concatenate([f.u, f.ubz[bounded]])
        self._m_a = f.m
        self._clip(self._l)
        self._clip(self._u)
        self._solver = osqp.OSQP()
        self._solver.setup(
            sp.triu(f.H, format="csc"), f.q.copy(), A_full, self._l, self._u,
            **osqp_settings(self.settings),
        )
        position = {int(v): i for i, v in enumerate(bounded)}
        bound_shift = np.array(
            [f.m + position.get(int(f.shift(np.arange(f.n))[v]), i) for i, v in enumerate(bounded)],
            dtype=int,
        )
        self._row_shift = np.concatenate([f.row_shift, bound_shift])
        self._z: np.ndarray | None = None
        self._y: np.ndarray | None = None

    @staticmethod
    def _clip(v: np.ndarray) -> None:
        np.clip(v, -BIG, BIG, out=v)

    def reset(self) -> None:
        """Forget the warm start."""
        self._z = None
        self._y = None

    def solve(self, p: np.ndarray) -> QpSolution:
        """Update to parameters ``p``, warm start from the shifted last solution, solve."""
        t0 = time.perf_counter()
        f = self.form
        f.evaluate(p)
        m = self._m_a
        self._l[:m] = f.l
        self._u[:m] = f.u  # infinite bounds arrive as +-1e30, OSQP's infinity
        if f.A_varies:
            self._ax[self._ax_pos] = f.A_nz[self._ax_src]
            self._solver.update(q=f.q, l=self._l, u=self._u, Ax=self._ax)
        else:
            self._solver.update(q=f.q, l=self._l, u=self._u)
        if self.settings.warm_start and self._z is not None and self._y is not None:
            self._solver.warm_start(
                x=f.shift(self._z), y=self._y[self._row_shift]
            )
        res = self._solver.solve(raise_error=False)
        iterations = int(res.info.iter)
        refined = 0.0
        if (
            self.settings.polish
            and int(res.info.status_val) == 1
            and int(res.info.status_polish) != 1
            and self.settings.refine_unpolished
        ):
            # polish did not find the active set: iterate on from here at 1/100 of the
            # tolerances (warm, no refactorisation), then polish again
            eps_abs, eps_rel = self.settings.eps_abs, self.settings.eps_rel
            self._solver.warm_start(x=res.x, y=res.y)
            self._solver.update_settings(eps_abs=eps_abs * 1e-2, eps_rel=eps_rel * 1e-2)
            first = res
            res = self._solver.solve(raise_error=False)
            self._solver.update_settings(eps_abs=eps_abs, eps_rel=eps_rel)
            iterations += int(res.info.iter)
            refined = 1.0
            if int(res.info.status_val) != 1:  # refinement did not finish: keep the first answer
                res = first
                refined = -1.0
        elapsed = time.perf_counter() - t0
        status = _STATUS.get(int(res.info.status_val), "error")
        if refined < 0.0:
            status = "solved_inaccurate"  # ADMM accuracy only: neither polished nor refined
        z = np.asarray(res.x, dtype=float)
        found = status in ("solved", "solved_inaccurate") and bool(np.all(np.isfinite(z)))
        if found:
            self._z = z.copy()
            self._y = np.asarray(res.y, dtype=float).copy()
        else:
            z = np.full(f.n, np.nan)
        return QpSolution(
            found=found,
            z=z,
            inputs=f.inputs(z),
            status=status,
            iterations=iterations,
            solve_time_s=elapsed,
            raw_status=str(res.info.status),
            extras={"polish_status": float(res.info.status_polish), "refined": refined},
        )
