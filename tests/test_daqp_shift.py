"""DAQP on the QP moved to its unconstrained minimum (``solver.daqp_shift``) against the QP as is.

Agreement with independent implementations: ``daqp.Model`` on the unshifted QP (random strictly
convex QPs with soft rows, warm-started over several updates of the cost and the bounds, with a
dense ``A`` and with one whose rows see running sums of the inputs, as the MPC's do: the same
exit flags, solutions to 1e-8), the MPC's closed loop with the shift off (commands to 1e-9, the
same statuses and iterations) and CasADi + IPOPT on a pushed tick at N = 50 (inputs to 1e-6).
"""

from __future__ import annotations

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import DriveConfig, MpcConfig, SolverConfig
from dancempc.correctors.backends.daqp_ import SHIFT_MIN_HORIZON
from dancempc.correctors.backends.daqp_native import NativeDaqp, Shift, native_unavailable
from dancempc.correctors.mpc import MpcCorrector
from dancempc.robot.drive import Drive
from tests.test_daqp_native import lockstep

pytestmark = pytest.mark.skipif(
    native_unavailable() is not None, reason=f"DAQP native path: {native_unavailable()}"
)

X_TOL = 1e-8
"""Solution agreement [O(1) units]: the same LDP, formed with other roundings."""

DT = 0.02
DRIVE = Drive(DriveConfig())


def _problem(rng: np.random.Generator, stages: int, nu: int, m: int, sums: bool) -> dict:
    n = stages * nu
    M = rng.normal(size=(n, n))
    H = np.ascontiguousarray(M @ M.T + n * np.eye(n))
    if sums:  # rows of running sums of one or two stages' inputs (sparse A S^-1)
        Av = np.zeros((m, n))
        for i in range(m):
            k = int(rng.integers(stages))
            Av[i, k * nu : (k + 1) * nu] = rng.normal(size=nu)
            if k + 1 < stages and rng.random() < 0.5:
                Av[i, (k + 1) * nu : (k + 2) * nu] = rng.normal(size=nu)
        S = np.kron(np.tril(np.ones((stages, stages))), np.eye(nu))
        A = np.ascontiguousarray(Av @ S)
    else:
        A = np.ascontiguousarray(rng.normal(size=(m, n)))
    centre = A @ rng.normal(size=n) + rng.uniform(-0.05, 0.05, size=m)
    half = rng.uniform(0.1, 2.0, size=m)
    bu, bl = centre + half, centre - half
    infinite = rng.random(m) < 0.1  # DAQP's infinity stays infinite
    bu[infinite], bl[infinite] = 1e30, -1e30
    return {
        "H": H,
        "A": A,
        "f": rng.normal(size=n) * 5.0,
        "bu": bu,
        "bl": bl,
        "sense": np.where(rng.random(m) < 0.5, 8, 0).astype(np.intc),
        "rho": rng.uniform(1e-4, 1e-1, size=m),
        "w": rng.uniform(0.0, 10.0, size=m),
        "nu": nu,
    }


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    stages=st.integers(1, 6),
    nu=st.integers(1, 3),
    m=st.integers(1, 30),
    sums=st.booleans(),
)
def test_the_shifted_qp_has_the_qps_solution(
    seed: int, stages: int, nu: int, m: int, sums: bool
) -> None:
    rng = np.random.default_rng(seed)
    p = _problem(rng, stages, nu, m, sums)
    model = daqp.Model()
    model.setup(p["H"], p["f"].copy(), p["A"], p["bu"].copy(), p["bl"].copy(), p["sense"].copy())
    model.soft_weights(rho_l=p["rho"], rho_u=p["rho"], w_l=p["w"], w_u=p["w"])
    model.settings = {"iter_limit": 1000}
    f, bu, bl = p["f"].copy(), p["bu"].copy(), p["bl"].copy()
    shift = Shift(p["H"], p["A"], f, bu, bl, nu)
    if sums:
        assert shift.nnz_per_row <= 2 * nu
    native = NativeDaqp(
        p["H"], f, p["A"], bu, bl, p["sense"].copy(), p["rho"], p["w"], 1000, shift=shift
    )
    finite = bu < 1e30
    half = 0.5 * (bu - bl)
    for _ in range(5):  # warm start: the active set carries over between the solves
        f[:] = f + rng.normal(size=f.size)
        centre = p["A"] @ rng.normal(size=f.size)
        bu[finite] = (centre + half)[finite]
        bl[finite] = (centre - half)[finite]
        model.update(f=f, bupper=bu, blower=bl)
        x, _, flag, _ = model.solve()
        n_flag, _, _ = native.solve()
        assert n_flag == flag
        if flag > 0:
            np.testing.assert_allclose(native.x, x, rtol=0.0, atol=X_TOL)
    assert native.solve(update_A=True)[0] == -102  # a shift is for a constant A only


class _Circle:
    duration_s = 1e3

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        a = 1.0 * np.asarray(t, dtype=float)
        return np.stack([0.5 * np.sin(a), 0.5 * (1.0 - np.cos(a)), 0.3 + a], axis=-1)

    def velocity(self, t: float | np.ndarray) -> np.ndarray:
        a = 1.0 * np.asarray(t, dtype=float)
        return np.stack([0.5 * np.cos(a), 0.5 * np.sin(a), 1.0 + 0.0 * a], axis=-1)


def _corrector(shift: str, horizon: int = SHIFT_MIN_HORIZON, **solver: object) -> MpcCorrector:
    return MpcCorrector(
        MpcConfig(horizon=horizon),
        SolverConfig(backend="daqp", time_budget_s=10.0, daqp_shift=shift, **solver),  # type: ignore[arg-type]
        _Circle(),
        DRIVE,
        DT,
    )


def _shifted(c: MpcCorrector) -> bool:
    native = c.backend._native  # type: ignore[attr-defined]
    return native is not None and native.shift is not None


def test_auto_shifts_from_its_horizon_on() -> None:
    assert _shifted(_corrector("auto"))
    assert not _shifted(_corrector("auto", horizon=SHIFT_MIN_HORIZON - 1))
    assert _shifted(_corrector("on", horizon=10))
    assert not _shifted(_corrector("off"))
    assert not _shifted(_corrector("on", daqp_call="python"))  # daqp.Model: as it is
    plan = MpcCorrector(
        MpcConfig(horizon=10, heading_linearisation="plan"),
        SolverConfig(backend="daqp", time_budget_s=10.0, daqp_shift="on"),
        _Circle(),
        DRIVE,
        DT,
    )
    assert not _shifted(plan)  # A varies


@pytest.mark.parametrize("tick_map", ["compiled", "numpy"])  # the native step / three calls
def test_closed_loop_shifted_equals_unshifted_and_ipopt(tick_map: str) -> None:
    a, b = _corrector("off", tick_map=tick_map), _corrector("on", tick_map=tick_map)
    assert not _shifted(a) and _shifted(b)
    solutions = []
    solve = b.backend.solve

    def recorded(*args: object, **kwargs: object) -> object:
        solutions.append(solve(*args, **kwargs))  # type: ignore[arg-type]
        return solutions[-1]

    b.backend.solve = recorded  # type: ignore[method-assign]

    def against_ipopt(k: int) -> None:
        if k == 60 and tick_map == "numpy":  # mid-push: CasADi + IPOPT on this tick's QP
            prm = b.last_params
            assert prm is not None
            qp = b.qp
            u, ok = qp.ipopt_inputs(qp.ipopt_solver(), qp.pack_full(prm))
            assert ok
            np.testing.assert_allclose(solutions[-1].inputs, u, rtol=0.0, atol=1e-6)

    lockstep(a, b, (0.0, 0.0, 0.3), 110, (0.4, 1.6), (0.6, 0.4, 0.8), 1e-9, against_ipopt)
