"""CasADi's conic interface (``casadi.conic``), for comparison: OSQP, qpOASES, HPIPM.

Each call converts numpy to DM and hands every matrix to the solver again, which costs about
150-200 us a call on top of the solver (DESIGN section 8). qpOASES and HPIPM get the condensed
dense QP (HPIPM as a one-stage OCP, its infinite bounds replaced by ``hpipm_inf``, 1e3: with
CasADi's default 1e8 it stalls); CasADi's OSQP gets the sparse form.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from dancempc.config import SolverConfig
from dancempc.correctors.backends.base import BIG, QpSolution
from dancempc.correctors.qp import MpcQp
from dancempc.correctors.status import SolverStatus

__all__ = ["CasadiConicBackend"]

HPIPM_INF = 1e3
"""CasADi's HPIPM replaces infinite bounds by this (DESIGN section 8)."""


class CasadiConicBackend:
    """``casadi.conic`` with plugin ``osqp``, ``qpoases`` or ``hpipm``; primal warm start."""

    def __init__(self, qp: MpcQp, solver: SolverConfig) -> None:
        plugin = solver.backend.removeprefix("casadi-")
        self.name: str = solver.backend
        self.qp = qp
        self.plugin = plugin
        self.form = f = qp.sparse if plugin == "osqp" else qp.dense
        s = solver.osqp
        opts: dict[str, Any] = {"error_on_fail": False}
        if plugin == "osqp":
            opts["osqp"] = {
                "eps_abs": s.eps_abs,
                "eps_rel": s.eps_rel,
                "max_iter": s.max_iter,
                "rho": s.rho,
                "adaptive_rho": s.adaptive_rho,
                "polish": s.polish,
                "polish_refine_iter": s.polish_refine_iter,
                "scaling": s.scaling,
                "check_termination": s.check_termination,
                "sigma": s.sigma,
                "alpha": s.alpha,
                "verbose": False,
            }
            opts["warm_start_dual"] = False
        elif plugin == "qpoases":
            opts.update({"printLevel": "none", "sparse": False})
        elif plugin == "hpipm":
            opts.update(
                {
                    "N": 0,
                    "nx": [f.n],
                    "nu": [0],
                    "ng": [f.m],
                    "inf": HPIPM_INF,
                    "hpipm": {
                        "iter_max": 200,
                        "res_g_max": 1e-10,
                        "res_b_max": 1e-10,
                        "res_d_max": 1e-10,
                        "res_m_max": 1e-10,
                    },
                }
            )
        else:
            raise ValueError(f"unknown CasADi conic plugin {plugin!r}")
        self._solver = ca.conic(
            f"mpc_{plugin}", plugin, {"h": ca.DM(f.H).sparsity(), "a": f.A_sparsity}, opts
        )
        self._H = ca.DM(f.H)
        self._A = ca.DM(f.A_sparsity, f.A_nz)
        self._lbz = ca.DM(f.lbz)
        self._ubz = ca.DM(f.ubz)
        self._z: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the warm start."""
        self._z = None

    def _shift(self, z: np.ndarray) -> np.ndarray:
        return self.form.shift(z)

    def _inputs(self, z: np.ndarray) -> np.ndarray:
        return self.form.inputs(z)

    def solve(self, p: np.ndarray) -> QpSolution:
        """Evaluate the QP data at ``p`` and call the conic solver."""
        t0 = time.perf_counter()
        f = self.form
        f.evaluate(p)
        A = ca.DM(f.A_sparsity, f.A_nz) if f.A_varies else self._A
        args: dict[str, Any] = {
            "h": self._H,
            "g": f.q,
            "a": A,
            "lba": np.where(f.l <= -BIG, -np.inf, f.l),
            "uba": np.where(f.u >= BIG, np.inf, f.u),
            "lbx": self._lbz,
            "ubx": self._ubz,
        }
        if self._z is not None:
            args["x0"] = self._shift(self._z)
        res = self._solver(**args)
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        z = np.asarray(res["x"], dtype=float).ravel()
        success = bool(stats.get("success", False))
        raw = str(stats.get("return_status", ""))
        if success:
            status = SolverStatus.SOLVED
        elif "iter" in raw.lower() or "MAX" in raw:
            status = SolverStatus.MAX_ITER
        else:
            status = SolverStatus.ERROR
        found = success and bool(np.all(np.isfinite(z)))
        if found:
            self._z = z.copy()
        else:
            z = np.full(f.n, np.nan)
        iters = stats.get("iter_count", stats.get("iter", 0))
        return QpSolution(
            found=found,
            z=z,
            inputs=self._inputs(z),
            status=status,
            iterations=int(iters) if iters is not None else 0,
            solve_time_s=elapsed,
            raw_status=raw,
        )
