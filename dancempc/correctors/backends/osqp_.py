"""OSQP called directly: set up once, then per tick ``update(q, l, u[, Ax])``, warm start, solve.

The QP goes to OSQP in its velocity form (:attr:`MpcQp.velocity`: the commanded velocities as
variables, positions condensed into the cost), first with the soft rows hard and no slack
variables (:attr:`MpcQp.velocity_hard`, 75 variables and 275 rows at N = 25 against 275 and 675
with the slacks): when that problem is solved and the multipliers of its soft rows are at most
``w_slack``, its solution satisfies the optimality conditions of the soft QP with every slack
zero (the exact-penalty condition), so it is the soft QP's unique solution. Otherwise (a start
above a limit, a failed solve) the soft QP itself is solved, and the next tick starts there.

Active set first: before any ADMM iteration, the certified polish is tried from the last tick's
solution and multipliers shifted by a stage, i.e. from its active set. When that active set (or
one a few primal-dual corrections away) is this tick's, the certificate holds and the tick costs
one small Cholesky solve and no ADMM iteration (``iterations`` 0); otherwise ADMM runs warm from
the same point as before. Either way the answer is the certified exact solution, so the closed
loop is the same; what it removes is the deterministic ADMM spike of the first tick and of most
switches of the active set.
"""

from __future__ import annotations

import logging
import time
from types import SimpleNamespace

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.linalg.lapack import dposv

from dancempc.config import POLISH_CALLS, OsqpSettings, PolishCall, SolverConfig
from dancempc.correctors.backends.base import BIG, QpSolution
from dancempc.correctors.backends.polish_native import NativePolish, native_polish_reason
from dancempc.correctors.qp import MpcQp, _QpForm
from dancempc.correctors.status import SolverStatus

__all__ = ["OsqpBackend", "osqp_settings"]

logger = logging.getLogger(__name__)

_STATUS = {
    1: SolverStatus.SOLVED,
    2: SolverStatus.SOLVED_INACCURATE,
    3: SolverStatus.INFEASIBLE,
    4: SolverStatus.INFEASIBLE,
    5: SolverStatus.INFEASIBLE,
    6: SolverStatus.INFEASIBLE,
    7: SolverStatus.MAX_ITER,
    8: SolverStatus.TIME_LIMIT,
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


DEPENDENT_ROWS_PER_STAGE = 2
"""How many dependent active rows a stage may bring before the polish gives up (see
:class:`_ActiveSetPolish`): a degenerate vertex of one stage has one or two (three octagon faces
meeting, or a fourth mecanum wheel, with the body-speed rows)."""


class _ActiveSetPolish:
    """OSQP's polish step in numpy, with an optimality certificate.

    For ``min 0.5 z'Hz + q'z  s.t.  l <= A z <= u`` (``H`` constant and invertible): from ADMM's
    approximate ``(x, y)`` it guesses the active set as OSQP's polish does (a row is active where
    its multiplier outweighs its distance to the bound), solves the equality-constrained QP
    exactly (Schur complement on ``H^-1``, computed once; with a constant ``A`` also ``A H^-1``
    and ``A H^-1 A'`` once) and checks the KKT conditions: every row within its bounds (to
    ``tol``), every multiplier of the right sign. A wrong guess is corrected by a few primal-dual
    active-set steps (add the violated rows, drop those with a multiplier of the wrong sign).
    Only a certified point is returned, and then it is the exact solution of the QP.

    A row that depends on the active rows before it (a degenerate vertex: three octagon faces,
    four mecanum wheels) is left out and the rest factored again. More than ``max_drops`` such
    rows (:data:`DEPENDENT_ROWS_PER_STAGE` a stage) mean the corrections go round, adding violated
    rows that depend on the active ones and dropping them again: typically the QP with its soft
    rows hard is infeasible, so there is no certificate to find, and each drop cost a
    factorisation (up to 300 of them, ~20 ms, at N = 25 on the stiff partner). The polish then
    gives up (ADMM, or the soft QP, answers).
    """

    def __init__(
        self,
        H: np.ndarray,
        A: np.ndarray,
        varies: bool,
        eq: np.ndarray,
        soft: np.ndarray,
        rounds: int,
        max_drops: int,
        tol: float = 1e-9,
        call: PolishCall = "python",
    ) -> None:
        if call not in POLISH_CALLS:
            raise ValueError(f"polish call must be one of {list(POLISH_CALLS)}, got {call!r}")
        self._H_inv = np.linalg.inv(H)
        self.A = A
        self.fixed = not varies
        self._AH = self._M = self._G = np.zeros((0, 0))
        n = H.shape[0]
        if self.fixed:
            self._G = np.vstack([self._H_inv, A @ self._H_inv])  # H^-1 q and A H^-1 q at once
            self._AH = self._G[n:]
            self._M = self._AH @ A.T
        self._n = n
        self._eq = eq
        self._any_eq = bool(eq.any())
        self._soft = soft
        self.rounds = rounds
        self.max_drops = max_drops
        self.tol = tol
        self.native: NativePolish | None = None
        """The same rounds in one C call (constant ``A`` only; ``solver.osqp.polish_call``)."""
        if call != "python" and self.fixed:
            reason = native_polish_reason()
            if reason is None:
                self.native = NativePolish(A, self._G, self._M, eq, soft, rounds, max_drops, tol)
            elif call == "native":
                raise RuntimeError(f"solver.osqp.polish_call 'native' is unavailable: {reason}")
            else:
                logger.info("certified polish in NumPy (polish_call auto): %s", reason)
        elif call == "native":
            raise RuntimeError(
                "solver.osqp.polish_call 'native' needs a constant A (heading frozen, no floor)"
            )
        self.call = "native" if self.native is not None else "python"
        """How :meth:`solve` runs: ``native`` (C) or ``python`` (NumPy)."""

    def solve(
        self,
        q: np.ndarray,
        l: np.ndarray,  # noqa: E741 - OSQP's name for the lower bound
        u: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,  # noqa: E741
    ) -> tuple[np.ndarray, float, np.ndarray] | None:
        """The certified solution, its largest |soft-row multiplier| and every multiplier.

        The multipliers follow OSQP's sign convention (> 0 at an upper bound); None when no
        certified point was found.
        """
        if self.native is not None:
            return self.native.solve(q, l, u, x, y)
        A, tol, fixed = self.A, self.tol, self.fixed
        Ax = A @ x
        upper = u - Ax < y
        lower = Ax - l < -y
        if fixed:
            GQ = self._G @ q
            Hq, AHq = GQ[: self._n], GQ[self._n :]
        else:
            Hq = self._H_inv @ q
            AHq = A @ Hq
        u_tol, l_tol = u + tol, l - tol
        if not (upper.any() or lower.any() or self._any_eq):  # the usual tick: nothing active
            z_free = -AHq
            over, under = z_free > u_tol, z_free < l_tol
            if not (over.any() or under.any()):
                return -Hq, 0.0, np.zeros_like(u)
            upper, lower = over, under
        else:
            upper |= self._eq
            lower &= ~upper
        if not fixed:
            return self._rounds(l, u, x, upper, lower, Hq, AHq, u_tol, l_tol)
        # constant A: S = A_a H^-1 A_a' is M[act][:, act] and the active rows' part of A z is
        # lam @ M[act] (M = A H^-1 A' is symmetric; its rows are a contiguous gather);
        # H^-1 A_a' lam only for the certified point
        M, eq, any_eq = self._M, self._eq, self._any_eq
        rhs_u, rhs_l, free = -(u + AHq), -(l + AHq), -AHq
        seen: set[bytes] = set()
        rounds = steps = drops = 0
        while rounds <= self.rounds and steps <= self.rounds + u.size:
            steps += 1
            act = np.flatnonzero(upper | lower)
            if act.size == 0:
                over, under = free > u_tol, free < l_tol
                if not (over.any() or under.any()):
                    return -Hq, 0.0, np.zeros_like(u)
                upper, lower = over, under
                continue
            up = upper[act]
            M_a = M[act]
            S = M_a[:, act]
            # S = A_a H^-1 A_a' is positive definite when the active rows are independent (more
            # rows than variables never are: the factorisation drops one at a time, as below)
            _, lam, info = dposv(S, np.where(up, rhs_u[act], rhs_l[act]))
            if info > 0:
                # row info-1 depends on the rows before it (e.g. three of the octagon's faces,
                # or four mecanum wheels): leave it out and factor again (not a round)
                drops += 1
                if drops > self.max_drops:  # the corrections go round: no certificate
                    return None
                dependent = act[info - 1]
                upper[dependent] = lower[dependent] = False
                continue
            if info != 0:
                return None
            rounds += 1
            Az = free - lam @ M_a
            over, under = Az > u_tol, Az < l_tol
            if any_eq:
                wrong = np.where(up, (lam < -tol) & ~eq[act], lam > tol)
            else:
                wrong = np.where(up, -lam, lam) > tol
            bad = wrong.any()
            if not (bad or over.any() or under.any()):
                z = -Hq - self._AH[act].T @ lam
                y_all = np.zeros_like(u)
                y_all[act] = lam
                return z, float(np.max(np.abs(lam[self._soft[act]]), initial=0.0)), y_all
            key = act.tobytes() + up.tobytes()
            if key in seen:  # the corrections cycle: no certificate from here
                return None
            seen.add(key)
            if bad:
                drop = act[wrong]
                upper[drop] = lower[drop] = False
            upper |= over
            lower |= under
        return None

    def _rounds(
        self,
        l: np.ndarray,  # noqa: E741
        u: np.ndarray,
        x: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray,
        Hq: np.ndarray,
        AHq: np.ndarray,
        u_tol: np.ndarray,
        l_tol: np.ndarray,
    ) -> tuple[np.ndarray, float, np.ndarray] | None:
        """The active-set rounds of :meth:`solve` when ``A`` varies (nothing precomputed)."""
        A, tol = self.A, self.tol
        rounds = steps = drops = 0
        while rounds <= self.rounds and steps <= self.rounds + u.size:
            steps += 1
            act = np.flatnonzero(upper | lower)
            if act.size == 0:
                over, under = -AHq > u_tol, -AHq < l_tol
                if not (over.any() or under.any()):
                    return -Hq, 0.0, np.zeros_like(u)
                upper, lower = over, under
                continue
            up = upper[act]
            b_a = np.where(up, u[act], l[act])
            AH = A[act] @ self._H_inv
            S = AH @ A[act].T
            _, lam, info = dposv(S, -(b_a + AHq[act]))
            if info > 0:  # a dependent row (see solve)
                drops += 1
                if drops > self.max_drops:
                    return None
                dependent = act[info - 1]
                upper[dependent] = lower[dependent] = False
                continue
            if info != 0:
                return None
            rounds += 1
            Az = -AHq - A @ (AH.T @ lam)
            over, under = Az > u_tol, Az < l_tol
            wrong = np.zeros_like(upper)
            wrong[act] = np.where(up, (lam < -tol) & ~self._eq[act], lam > tol)
            if not (over.any() or under.any() or wrong.any()):
                z = -Hq - AH.T @ lam
                y_all = np.zeros_like(u)
                y_all[act] = lam
                return z, float(np.max(np.abs(lam[self._soft[act]]), initial=0.0)), y_all
            upper = (upper & ~wrong) | over
            lower = (lower & ~wrong) | under
        return None


def _exact(x: np.ndarray, soft_multiplier: float, y: np.ndarray) -> SimpleNamespace:
    """A certified solution found without ADMM, shaped like :meth:`_Instance._solve`'s."""
    info = SimpleNamespace(status_val=1, iter=0, status="solved", status_polish=1)
    return SimpleNamespace(x=x, y=y, soft_multiplier=soft_multiplier, info=info)


class _Instance:
    """One form of the QP in one ``osqp.OSQP`` workspace, polished by :class:`_ActiveSetPolish`.

    The variable bounds (slacks >= 0) become identity rows appended to ``A``. When ``A`` depends
    on the parameters (heading linearisation ``plan`` or a floor), its nonzeros are updated each
    tick (OSQP then refactors its KKT matrix); otherwise only ``q``, ``l`` and ``u`` change.
    OSQP's own polish is off: the certified polish replaces it.
    """

    def __init__(
        self, form: _QpForm, settings: OsqpSettings, certify: bool, **overrides: object
    ) -> None:
        self.form = f = form
        self.settings = settings
        bounded = np.flatnonzero(np.isfinite(f.lbz) | np.isfinite(f.ubz))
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
        self.m = f.m
        np.clip(self._l, -BIG, BIG, out=self._l)
        np.clip(self._u, -BIG, BIG, out=self._u)
        options = osqp_settings(settings)
        options.update(overrides)
        options["polishing"] = settings.polish and not certify  # the certified one replaces it
        self._eps = (float(options["eps_abs"]), float(options["eps_rel"]))  # type: ignore[arg-type]
        self.solver = osqp.OSQP()
        self.solver.setup(
            sp.triu(f.H, format="csc"), f.q.copy(), A_full, self._l, self._u, **options
        )
        # the compiled solver behind the Python wrapper: its update/solve skip the wrapper's
        # per-call bookkeeping (~75 us a tick here); the wrapper is used if it is not there
        self._ext = getattr(self.solver, "_solver", None)
        if not all(hasattr(self._ext, k) for k in ("update_data_vec", "solve", "solution")):
            self._ext = None
        position = {int(v): i for i, v in enumerate(bounded)}
        bound_shift = np.array(
            [f.m + position.get(int(f.shift(np.arange(f.n))[v]), i) for i, v in enumerate(bounded)],
            dtype=int,
        )
        self._row_shift = np.concatenate([f.row_shift, bound_shift])
        self._polish: _ActiveSetPolish | None = None
        if settings.polish and certify:
            A_dense = np.vstack([f.A_dense(), E.toarray()])
            no = np.zeros(n_b, dtype=bool)
            self._polish = _ActiveSetPolish(
                f.H.toarray(),
                A_dense,
                f.A_varies,
                np.concatenate([f.eq, no]),
                np.concatenate([f.soft, no]),
                settings.polish_rounds,
                DEPENDENT_ROWS_PER_STAGE * int(np.unique(f.row_stage[f.row_stage >= 0]).size),
                call=settings.polish_call if not f.A_varies else "python",
            )
        self.z: np.ndarray | None = None
        self.y: np.ndarray | None = None

    def reset(self) -> None:
        self.z = None
        self.y = None

    def solve(self, p: np.ndarray, evaluated: bool = False) -> tuple[SimpleNamespace, int, str]:
        """Update to ``p``, warm start from the shifted last solution, solve, polish.

        ``evaluated``: the form's data are already those of ``p`` (the corrector's compiled
        tick map wrote them).

        Returns OSQP's result (``x`` replaced by the polished solution when certified), the
        iterations and how the answer was found: ``certified``, ``refined`` (certified after
        ADMM iterated on at 1/100 of the tolerances), ``polished`` (not certified, but OSQP's own
        polish succeeded), ``admm`` (polish off) or ``uncertified``.
        """
        f, settings, solver = self.form, self.settings, self.solver
        if not evaluated:
            f.evaluate(p)
        m = self.m
        self._l[:m] = f.l
        self._u[:m] = f.u  # infinite bounds arrive as +-1e30, OSQP's infinity
        if f.A_varies:
            self._ax[self._ax_pos] = f.A_nz[self._ax_src]
            if self._polish is not None:
                self._polish.A[f._A_rows, f._A_cols] = f.A_nz
        if settings.warm_start and self.z is not None and self.y is not None:
            x_warm, y_warm = f.shift(self.z), self.y[self._row_shift]
            if self._polish is not None:
                # the last tick's active set, shifted a stage, is usually this tick's: try it
                # (with the polish's active-set corrections) before any ADMM iteration; OSQP
                # gets this tick's data only when ADMM runs
                guess = self._polish.solve(f.q, self._l, self._u, x_warm, y_warm)
                if guess is not None and np.isfinite(guess[0]).all():
                    return _exact(*guess), 0, "certified"
            self._update()
            solver.warm_start(x=x_warm, y=y_warm)
        else:
            self._update()
        res = self._solve()
        iterations = res.info.iter
        if self._polish is not None and self._certify(res):
            return res, iterations, "certified"
        if not settings.polish:
            return res, iterations, "admm"
        if res.info.status_val == 1 and res.info.status_polish == 1:
            return res, iterations, "polished"
        if not (settings.refine_unpolished and res.info.status_val == 1):
            return res, iterations, "uncertified"
        # the active set was not found: iterate on from here at 1/100 of the tolerances
        # (warm, no refactorisation), then polish again
        eps_abs, eps_rel = self._eps
        solver.warm_start(x=res.x, y=res.y)
        solver.update_settings(eps_abs=eps_abs * 1e-2, eps_rel=eps_rel * 1e-2)
        first = res
        res = self._solve()
        solver.update_settings(eps_abs=eps_abs, eps_rel=eps_rel)
        iterations += res.info.iter
        if res.info.status_val != 1:  # the refinement did not finish: keep the first answer
            return first, iterations, "uncertified"
        if self._polish is not None and self._certify(res):
            return res, iterations, "refined"
        return res, iterations, "refined_admm"  # ADMM at 1/100 of the tolerances

    def _update(self) -> None:
        """Give OSQP the data of the last :meth:`_QpForm.evaluate` (``A`` only if it varies)."""
        f, ext, solver = self.form, self._ext, self.solver
        if ext is not None:
            ext.update_data_vec(q=f.q, l=self._l, u=self._u)
            if f.A_varies:
                ext.update_data_mat(P_x=None, P_i=None, A_x=self._ax, A_i=None)
        elif f.A_varies:
            solver.update(q=f.q, l=self._l, u=self._u, Ax=self._ax)
        else:
            solver.update(q=f.q, l=self._l, u=self._u)

    def _certify(self, res: SimpleNamespace) -> bool:
        """Replace ADMM's ``x`` by the certified polished solution; False if there is none."""
        assert self._polish is not None
        x, y = res.x, res.y
        if res.info.status_val not in (1, 2):  # ADMM solved (or inaccurate): max_iter stays
            return False
        # the certificate checks the polished point itself, whatever guess x, y made it
        polished = self._polish.solve(self.form.q, self._l, self._u, x, y)
        if polished is None or not np.all(np.isfinite(polished[0])):
            return False
        res.admm_x = x
        res.x, res.soft_multiplier, _ = polished
        return True

    def _solve(self) -> SimpleNamespace:
        """Solve; ``x``, ``y`` and the info fields used here, copied."""
        ext = self._ext
        if ext is None:
            res = self.solver.solve(raise_error=False)
            info, x, y = res.info, res.x, res.y
        else:
            ext.solve()
            info, x, y = ext.info, ext.solution.x, ext.solution.y
        return SimpleNamespace(
            x=np.asarray(x, dtype=float),
            y=np.asarray(y, dtype=float),
            soft_multiplier=0.0,
            info=SimpleNamespace(
                status_val=int(info.status_val),
                iter=int(info.iter),
                status=str(info.status),
                status_polish=int(info.status_polish),
            ),
        )

    def keep(self, res: SimpleNamespace) -> None:
        """Remember a usable solution as the next warm start (ADMM's own iterate)."""
        self.z = getattr(res, "admm_x", res.x)
        self.y = res.y


class OsqpBackend:
    """The velocity form solved by OSQP's own Python API, soft rows hard first (module doc).

    ``solver.osqp.hard_first = false`` always solves the soft QP (with its slack variables).
    """

    name = ""
    """The registry name (set by :func:`~dancempc.correctors.backends.make_backend`)."""

    def __init__(self, qp: MpcQp, solver: SolverConfig) -> None:
        self.qp = qp
        self.settings = s = solver.osqp
        self.w_slack = float(qp.config.w_slack)
        # the soft QP (rare: a start above a limit): the sparse form with OSQP's own polish
        self._soft = _Instance(qp.sparse, s, certify=False)
        self._hard: _Instance | None = None
        if s.hard_first and s.polish:  # the exact-penalty check needs the certified multipliers
            # ADMM only has to find the active set: loose tolerances, checked every iteration
            self._hard = _Instance(
                qp.velocity_hard,
                s,
                certify=True,
                max_iter=min(s.max_iter, s.hard_max_iter),
                eps_abs=s.hard_eps,
                eps_rel=s.hard_eps,
                check_termination=1,
            )
        self._use_soft = False  # the last tick needed the slacks: start with the soft QP
        self._slacks = np.flatnonzero(np.isfinite(self._soft.form.lbz))
        self.form = (self._hard or self._soft).form
        """The form a corrector's tick map evaluates (:attr:`takes_evaluated`): the hard one,
        which every tick solves first; the soft one updates itself from ``p`` when it runs."""
        self.takes_evaluated = self._hard is not None

    @property
    def polish_call(self) -> str:
        """How the certified polish runs: ``native``, ``python`` or "" (none).

        "" when ``polish`` or ``hard_first`` is off (no hard-first solve to polish).
        """
        polish = self._hard._polish if self._hard is not None else None
        return polish.call if polish is not None else ""

    def reset(self) -> None:
        """Forget the warm start."""
        self._soft.reset()
        if self._hard is not None:
            self._hard.reset()
        self._use_soft = False

    def solve(self, p: np.ndarray, evaluated: bool = False) -> QpSolution:
        """Update to parameters ``p``, warm start from the shifted last solution, solve.

        ``evaluated``: :attr:`form` (the hard form) already holds the data of ``p``.
        """
        t0 = time.perf_counter()
        iterations = 0
        hard = self._hard
        if hard is not None and not self._use_soft:
            res, iterations, how = hard.solve(p, evaluated)
            if how in ("certified", "refined"):
                hard.keep(res)
                if res.soft_multiplier <= self.w_slack:  # exact penalty: every slack is zero
                    return self._solution(hard, res, iterations, how, t0)
        res, n_iter, how = self._soft.solve(p)
        return self._solution(self._soft, res, iterations + n_iter, how, t0)

    def _solution(
        self, used: _Instance, res: SimpleNamespace, iterations: int, how: str, t0: float
    ) -> QpSolution:
        status = _STATUS.get(res.info.status_val, SolverStatus.ERROR)
        if status == SolverStatus.SOLVED_INACCURATE and how in ("certified", "refined"):
            status = SolverStatus.SOLVED  # the certificate makes it exact whatever ADMM's accuracy
        if how == "uncertified" and status == SolverStatus.SOLVED:
            status = SolverStatus.SOLVED_INACCURATE  # ADMM accuracy only: not polished/refined
        f = used.form
        z = res.x
        found = status.usable and bool(np.all(np.isfinite(z)))
        if found:
            used.keep(res)
            if used is self._soft:
                self._use_soft = bool(np.max(z[self._slacks], initial=0.0) > 1e-7)
        else:
            z = np.full(f.n, np.nan)
            self._use_soft = False
        inputs = f.inputs(z)
        elapsed = time.perf_counter() - t0
        return QpSolution(
            found=found,
            z=z,
            inputs=inputs,
            status=status,
            iterations=iterations,
            solve_time_s=elapsed,
            raw_status=f"{res.info.status}, {how}",
            extras={
                "polish_status": float(how in ("certified", "refined", "polished")),
                "refined": float(how in ("refined", "refined_admm")),
                "soft": float(used is self._soft),
            },
        )
