"""OSQP backend's certified active-set polish: exact against DAQP (an independent active-set
solver), and no ADMM at the release of a push (issue 13).

Tolerances: a certified point satisfies the KKT conditions to 1e-9 (the polish's ``tol``);
against DAQP (primal tolerance 1e-9 here) the solutions agree to 1e-6 in the inputs.
"""

from __future__ import annotations

import math
from unittest import mock

import daqp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import DriveConfig, MpcConfig, OsqpSettings, SolverConfig
from dancempc.correctors.backends import make_backend, osqp_
from dancempc.correctors.backends.osqp_ import _ActiveSetPolish
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.mpc import MpcCorrector
from dancempc.robot.drive import Drive
from tests.test_mpc import Circle  # the same 0.6 m circle as the MPC tests

DT = 0.02
DRIVE = Drive(DriveConfig())


class _Recorder:
    """Wraps a backend; keeps every (parameters, solution) it was asked."""

    def __init__(self, backend):
        self.backend, self.name = backend, backend.name
        self.calls: list = []

    def reset(self) -> None:
        self.backend.reset()

    @property
    def form(self):
        return self.backend.form

    @property
    def takes_evaluated(self):
        return self.backend.takes_evaluated

    def solve(self, p, evaluated=False):
        sol = self.backend.solve(p, evaluated)
        self.calls.append((p.copy(), sol))
        return sol


def _push_and_release(rounds: int, ticks: int = 140, call: str = "auto"):
    """``benchmarks/mpc_step.py``'s loop at N = 25: a push on every axis from 1 s to 2.5 s
    (``call``: ``solver.osqp.polish_call``)."""
    solver = SolverConfig(
        backend="osqp",
        osqp=OsqpSettings(polish_rounds=rounds, polish_call=call),  # type: ignore[arg-type]
        time_budget_s=1.0,
    )
    c = MpcCorrector(MpcConfig(horizon=25), solver, Circle(), DRIVE, DT)
    rec = _Recorder(c.backend)
    c.backend = rec
    pose, vel = np.zeros(3), np.zeros(3)
    c.reset(pose)
    rec.calls.clear()  # not the warm-up solve
    gain = -math.expm1(-DT / 0.03)
    for k in range(ticks):
        push = 1.0 <= k * DT < 2.5
        out = c.step(
            CorrectorInput(
                t_s=k * DT,
                pose=pose.copy(),
                velocity=vel.copy(),
                q_human=np.array([0.5, 0.3, 0.4]) if push else np.zeros(3),
                human_active=np.array([push] * 3),
            )
        )
        vel = vel + gain * (out.cmd - vel)
        pose = pose + DT * vel
    return c, rec.calls


def test_release_of_a_push_needs_no_admm_and_is_exact():
    """The release tick (2.5 s) switches tens of rows at once; the polish finds that active set
    from the last one, so no tick iterates, and the release's answer is DAQP's."""
    release = int(round(2.5 / DT))
    c, calls = _push_and_release(rounds=OsqpSettings().polish_rounds, ticks=release + 1)
    assert [sol.iterations for _, sol in calls] == [0] * len(calls)
    assert all("certified" in sol.raw_status for _, sol in calls)
    p, sol = calls[release]
    n_active = int(np.count_nonzero(c.backend.backend._hard.y))  # the release tick's
    assert n_active > 20  # far from the push's last tick (nothing active)
    exact = make_backend(c.qp, SolverConfig(backend="daqp")).solve(p)
    assert exact.found
    np.testing.assert_allclose(sol.inputs, exact.inputs, rtol=0, atol=1e-6)


def test_few_rounds_leave_the_release_to_admm():
    """The test above looks where it should: with 4 rounds the release tick needs ADMM."""
    _, calls = _push_and_release(rounds=4, ticks=130)
    iterations = [sol.iterations for _, sol in calls]
    assert iterations[int(round(2.5 / DT))] > 0
    assert sum(1 for i in iterations if i) == 1


def _rate_limited_qp(n: int, target: np.ndarray, limit: float, bounds: bool, dup: bool):
    """Track ``target`` with a velocity v_1..v_n whose steps are limited (a rate row per stage,
    the bound ``limit``, from v_0 = 0); ``bounds`` adds |v_k| <= 1 (whose first row is the first
    rate row's direction: nearly dependent), ``dup`` repeats half the rate rows (dependent)."""
    D = np.eye(n) - np.eye(n, k=-1)
    H = 2.0 * (np.eye(n) + 0.01 * D.T @ D)
    q = -2.0 * target
    blocks, bound = [D], [np.full(n, limit)]
    if bounds:
        blocks.append(np.eye(n))
        bound.append(np.ones(n))
    if dup:
        blocks.append(D[: n // 2])
        bound.append(np.full(n // 2, limit))
    A, u = np.vstack(blocks), np.concatenate(bound)
    return H, q, A, -u, u


RATE_QPS = {
    "n": st.integers(3, 30),
    "level": st.floats(-3.0, 3.0),
    "noise": st.lists(st.floats(-1.0, 1.0), min_size=30, max_size=30),
    "limit": st.floats(0.05, 1.0),
    "bounds": st.booleans(),
    "dup": st.booleans(),
    "warm": st.booleans(),
}
"""Draws of :func:`_rate_limited_qp`'s problems and a warm start (also test_polish_native.py)."""


@settings(max_examples=60, deadline=None)
@given(**RATE_QPS, varies=st.booleans())
def test_polish_is_none_or_the_exact_solution(n, level, noise, limit, bounds, dup, warm, varies):
    """From any guess (the unconstrained start or a random one) the polish returns nothing or a
    point satisfying the KKT conditions: DAQP's solution, to 1e-6. On a ramp of rate limits
    from the unconstrained start (the release's wave of saturating stages) it certifies."""
    target = level + 0.5 * np.asarray(noise[:n])
    H, q, A, lo, up = _rate_limited_qp(n, target, limit, bounds, dup)
    m = A.shape[0]
    polish = _ActiveSetPolish(H, A.copy(), varies, np.zeros(m, bool), np.ones(m, bool), 25, m)
    rng = np.random.default_rng(n)
    x0 = rng.standard_normal(n) if warm else np.zeros(n)
    y0 = rng.standard_normal(m) if warm else np.zeros(m)
    got = polish.solve(q, lo, up, x0, y0)
    x_ref, _, flag, _ = daqp.solve(
        H, q, A, up.copy(), lo.copy(), np.zeros(m, dtype=np.int32), primal_tol=1e-9
    )
    assert flag == 1
    if not (warm or bounds) and n <= 25:
        assert got is not None  # a rate ramp from the unconstrained start: within 25 rounds
    if got is None:
        return
    z, _, y = got
    Az = A @ z
    assert np.all(Az <= up + 1e-9) and np.all(Az >= lo - 1e-9)
    np.testing.assert_allclose(H @ z + q + A.T @ y, 0.0, atol=1e-8)  # stationarity
    assert np.all(y[Az < up - 1e-7] <= 1e-9) and np.all(y[Az > lo + 1e-7] >= -1e-9)
    np.testing.assert_allclose(z, x_ref, rtol=0, atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(4, 24),
    copies=st.integers(1, 6),
    max_drops=st.integers(0, 40),
    level=st.floats(1.0, 3.0),
    varies=st.booleans(),
)
def test_dependent_rows_cost_at_most_max_drops_factorisations(n, copies, max_drops, level, varies):
    """Every rate row repeated ``copies`` more times (dependent), all of them guessed active: the
    polish factors at most ``max_drops`` + its rounds + 1 times, and returns nothing or the exact
    solution (DAQP's, 1e-6); it certifies exactly when an unbounded polish certifies with at most
    ``max_drops`` drops (a row left out because it depends on the active rows), and then gives
    the same point. The drops needed are more than the dependent rows where a row and its copy
    leave the active set and come back together (``make fuzz``: 15 rows, one copy each, needed
    17 drops). (Unbounded, a stiff partner's infeasible hard QP took ~300 factorisations,
    ~20 ms, per tick at N = 25.)"""
    D = np.eye(n) - np.eye(n, k=-1)
    H = 2.0 * (np.eye(n) + 0.01 * D.T @ D)
    q = -2.0 * np.full(n, level)  # far beyond what the rate limit lets the ramp reach: all active
    A = np.vstack([D] * (copies + 1))
    m = A.shape[0]
    up = np.full(m, 0.1)
    rounds = 25
    real = osqp_.dposv

    def solve(budget):
        calls, drops = [], []

        def counting(S, b):
            out = real(S, b)
            calls.append(S.shape[0])
            drops.append(out[2] > 0)
            return out

        polish = _ActiveSetPolish(
            H, A.copy(), varies, np.zeros(m, bool), np.ones(m, bool), rounds, budget
        )
        with mock.patch.object(osqp_, "dposv", counting):
            got = polish.solve(q, -up, up, np.zeros(n), np.full(m, 1.0))  # all guessed active
        return got, len(calls), int(np.sum(drops))

    got, calls, _ = solve(max_drops)
    assert calls <= max_drops + rounds + 2
    free, _, needed = solve(10**6)
    if free is not None and needed <= max_drops:
        assert got is not None
        np.testing.assert_array_equal(got[0], free[0])
    elif free is None or needed > max_drops:
        assert got is None
    if got is not None:
        x_ref, _, flag, _ = daqp.solve(
            H, q, A, up.copy(), -up.copy(), np.zeros(m, dtype=np.int32), primal_tol=1e-9
        )
        assert flag == 1
        np.testing.assert_allclose(got[0], x_ref, rtol=0, atol=1e-6)
