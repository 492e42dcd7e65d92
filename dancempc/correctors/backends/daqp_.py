"""DAQP (dual active-set, exact) on the condensed dense QP, through ``daqp.Model``."""

from __future__ import annotations

import logging
import time

import daqp
import numpy as np

from dancempc.config import SolverConfig
from dancempc.correctors.backends.base import QpSolution
from dancempc.correctors.backends.daqp_native import (
    NativeDaqp,
    NativeStep,
    Shift,
    native_unavailable,
)
from dancempc.correctors.qp import NU, MpcQp
from dancempc.correctors.status import SolverStatus
from dancempc.correctors.tickmap import StepTail, TickMap
from dancempc.floats import all_finite

__all__ = ["DaqpBackend"]

logger = logging.getLogger(__name__)

_STATUS = {
    1: SolverStatus.SOLVED,
    2: SolverStatus.SOLVED,  # optimal, some soft constraint violated
    -1: SolverStatus.INFEASIBLE,
    -2: SolverStatus.ERROR,  # cycling
    -3: SolverStatus.INFEASIBLE,  # unbounded
    -4: SolverStatus.MAX_ITER,
    -5: SolverStatus.ERROR,  # non-convex
    -6: SolverStatus.ERROR,  # overdetermined initial active set
    -7: SolverStatus.TIME_LIMIT,
}

_RAW_STATUS: dict[int, str] = {}


def _raw_status(exitflag: int) -> str:
    """``"exitflag <n>"``, made once per flag (a string per tick costs ~0.5 us)."""
    text = _RAW_STATUS.get(exitflag)
    if text is None:
        text = _RAW_STATUS[exitflag] = f"exitflag {exitflag}"
    return text


_SOFT = 8
"""DAQP's sense flag of a soft constraint."""

SHIFT_MIN_HORIZON = 50
"""``solver.daqp_shift: auto`` moves the QP from this horizon on (docs/mpc.md, Long horizons)."""


class DaqpBackend:
    """The condensed QP without slack variables: DAQP's own soft constraints carry them.

    For a soft row DAQP penalises the violation ``s`` by ``w s + s^2 / (2 rho)`` with per-row
    weights (``Model.soft_weights``, in the problem's own units); with ``w = w_slack`` and
    ``rho = 1 / (2 w_slack_quadratic)`` that is exactly the explicit-slack QP the other backends
    solve, with a third of the rows and no slack variables. ``H`` is factored once; per tick only
    ``f`` and the bounds are updated, and the active set carries over (warm start). If ``A``
    depends on the parameters (heading ``plan`` or a floor) it is updated too, which costs DAQP a
    re-factorisation of its LDP form (about 1 ms at N = 25): use heading ``frozen`` for speed.

    ``solver.daqp_call``: ``python`` drives DAQP through ``daqp.Model``; ``native`` through its C
    API (:mod:`~dancempc.correctors.backends.daqp_native`: the same calls without the Python
    layer); ``auto`` is native where its sources and a compiler are found, else python (logged).
    """

    takes_evaluated = True
    """``solve(p, evaluated=True)`` skips the form's update (a tick map made it)."""

    name = ""
    """The registry name (set by :func:`~dancempc.correctors.backends.make_backend`)."""

    def __init__(self, qp: MpcQp, solver: SolverConfig) -> None:
        self.qp = qp
        self.form = f = qp.dense_soft
        self.iter_limit = solver.daqp_iter_limit
        self._H = np.ascontiguousarray(f.H.toarray())
        self._A = np.ascontiguousarray(f.A_dense())
        self._sense = np.where(f.soft, _SOFT, 0).astype(np.intc)
        m = f.m
        cfg = qp.config
        self._w = np.full(m, cfg.w_slack)
        self._rho = np.full(m, 1.0 / (2.0 * cfg.w_slack_quadratic))
        # the data of the first set-up, which DAQP accepted: a reset starts from them (the
        # data of a failed tick may be ones it refuses, e.g. l > u)
        self._nominal = (f.q.copy(), f.u.copy(), f.l.copy())
        self.shift_mode = solver.daqp_shift
        self.call = self._resolve_call(solver.daqp_call)
        self._native: NativeDaqp | None = None
        if self.call == "native":
            try:
                self._native = self._make_native()
            except RuntimeError as error:  # the library could not be built or loaded
                if solver.daqp_call == "native":
                    raise
                logger.info("DAQP through daqp.Model (solver.daqp_call auto): %s", error)
                self.call = "python"
        if self._native is None:
            self._setup()

    def _make_native(self) -> NativeDaqp:
        """DAQP's C workspace on the form's own arrays (read in place every solve)."""
        f = self.form
        for name in ("q", "l", "u"):
            arr = getattr(f, name)
            if arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise RuntimeError(f"the form's {name} is not a contiguous float64 array")
        return NativeDaqp(
            self._H, f.q, self._A, f.u, f.l, self._sense.copy(), self._rho, self._w,
            self.iter_limit, shift=self._make_shift(),
        )  # fmt: skip

    def _make_shift(self) -> Shift | None:
        """The QP moved to its unconstrained minimum (``solver.daqp_shift``), or None.

        ``on``: wherever ``A`` is constant and the solution is the inputs, stage by stage (the
        running sum over the stages); ``auto``: also only from :data:`SHIFT_MIN_HORIZON` and
        where ``A S^-1`` has at most ``2 NU`` nonzeros a row (rows that see the velocities of
        one or two stages); ``off``: never.
        """
        f, mode = self.form, self.shift_mode
        if mode == "off" or f.A_varies or f._in_z is not None or not f._u_leading:
            return None
        if f.n != NU * self.qp.N or (mode == "auto" and self.qp.N < SHIFT_MIN_HORIZON):
            return None
        shift = Shift(self._H, self._A, f.q, f.u, f.l, NU)
        if mode == "auto" and shift.nnz_per_row > 2 * NU:
            logger.info("DAQP without the shift: A S^-1 has %.1f nonzeros a row", shift.nnz_per_row)
            return None
        return shift

    @staticmethod
    def _resolve_call(call: str) -> str:
        if call == "python":
            return call
        reason = native_unavailable()
        if reason is None:
            return "native"
        if call == "native":
            raise RuntimeError(f"solver.daqp_call 'native' is unavailable: {reason}")
        logger.info("DAQP through daqp.Model (solver.daqp_call auto): %s", reason)
        return "python"

    def _setup(self) -> None:
        self._model = daqp.Model()
        q0, u0, l0 = self._nominal
        flag = self._model.setup(
            self._H, q0.copy(), self._A, u0.copy(), l0.copy(), self._sense.copy()
        )
        if isinstance(flag, tuple):
            flag = flag[0]
        if flag < 0:
            raise RuntimeError(f"DAQP setup failed with exit flag {flag}")
        self._model.soft_weights(rho_l=self._rho, rho_u=self._rho, w_l=self._w, w_u=self._w)
        self._model.settings = {"iter_limit": int(self.iter_limit)}

    def reset(self) -> None:
        """Forget the warm start (a fresh DAQP workspace)."""
        if self._native is not None:
            f = self.form  # the native workspace reads the form's arrays: the nominal data
            for live, nominal in zip((f.q, f.u, f.l), self._nominal, strict=True):
                live[:] = nominal
            self._native.reset()
        else:
            self._setup()

    def solve(self, p: np.ndarray, evaluated: bool = False) -> QpSolution:
        """Update ``f``, the bounds (and ``A`` if it varies) to parameters ``p``, solve.

        ``evaluated``: the form's data are already those of ``p`` (the corrector's
        :class:`~dancempc.correctors.tickmap.TickMap` wrote them).
        """
        t0 = time.perf_counter()
        f = self.form
        if not evaluated:
            f.evaluate(p)  # infinite bounds arrive as +-1e30, DAQP's infinity
        if f.A_varies:
            self._A[f._A_rows, f._A_cols] = f.A_nz
        native = self._native
        if native is not None:
            exitflag, iterations, _ = native.solve(f.A_varies)
            z = native.x.copy()
        else:
            if f.A_varies:
                flag = self._model.update(f=f.q, A=self._A, bupper=f.u, blower=f.l)
            else:
                flag = self._model.update(f=f.q, bupper=f.u, blower=f.l)
            if flag < 0:  # the data were refused (e.g. l > u): no solve on stale data
                exitflag, iterations, z = flag, 0, np.full(f.n, np.nan)
            else:
                x, _fval, exitflag, info = self._model.solve()
                iterations = int(info.get("iterations", 0))
                z = np.asarray(x, dtype=float)
        return self._solution(int(exitflag), iterations, z, t0)

    def _solution(
        self, exitflag: int, iterations: int, z: np.ndarray, t0: float, finite: bool = False
    ) -> QpSolution:
        """The solve's outcome from DAQP's exit flag and ``x`` (timed from ``t0``, perf_counter).

        ``finite``: ``z`` is known to be finite (else it is checked). A failed solve (not
        MAX_ITER) resets the workspace: it is not a good warm start.
        """
        elapsed = time.perf_counter() - t0
        f = self.form
        status = _STATUS.get(exitflag, SolverStatus.ERROR)
        found = status == SolverStatus.SOLVED and (finite or all_finite(z))
        if not found:
            z = np.full(f.n, np.nan)
            if status != SolverStatus.MAX_ITER:
                self.reset()  # a failed workspace is not a good warm start
        return QpSolution(
            found=found,
            z=z,
            inputs=f.inputs(z),
            status=status,
            iterations=iterations,
            solve_time_s=elapsed,
            raw_status=_raw_status(exitflag),
        )

    def native_step(self, tick_map: TickMap, tail: StepTail) -> NativeStep | None:
        """The tick map, this backend's solve and the step tail as one C call, or None.

        Only through DAQP's C API (``daqp_call`` native), with both maps compiled, on a form
        whose ``A`` is constant and whose solution starts with the first input.
        """
        f = self.form
        if self._native is None or f.A_varies or tick_map.form is not f:
            return None
        if f._in_z is not None or not f._u_leading:  # x does not start with the inputs
            return None
        try:
            map_call, tail_call = tick_map.c_call(), tail.c_call()
            if map_call is None or tail_call is None:
                return None
            return NativeStep(
                self._native,
                map_call[0],
                tail_call[0],
                tick_map.raw,
                tick_map.P,
                tail.raw,
                keep=(map_call[1], tail_call[1]),
                affine=tick_map.affine,
            )
        except (OSError, RuntimeError, ValueError, AttributeError) as error:
            # e.g. arrays the C code cannot read in place, a library without the entry point
            logger.info("DAQP's native step unavailable (three calls instead): %s", error)
            return None

    def solve_step(self, step: NativeStep) -> tuple[QpSolution, bool]:
        """:meth:`solve` of the data the step's tick map writes, in ``step``'s one call.

        Returns the solution and whether the step tail was evaluated on it.
        """
        t0 = time.perf_counter()
        exitflag, iterations, tail_done = step.run()
        native = self._native
        assert native is not None
        # the step evaluated the tail only on a solved (exit flag 1 or 2), finite x: found
        sol = self._solution(exitflag, iterations, native.x.copy(), t0, finite=tail_done)
        return sol, tail_done
