"""The OSQP backend's certified polish in C (``solver.osqp.polish_call``) against the NumPy one.

The C rounds factor the same Schur complements with the same LAPACK routine; only the
matrix-vector products' summation order differs. So both must certify the same QPs (or both
give up), and their solutions and multipliers agree to 1e-9 (absolute: last-bit differences of
products of O(1) numbers, far below the certificate's own 1e-9 feasibility tolerance). The
NumPy polish is itself checked against DAQP in tests/test_osqp_polish.py.
"""

from __future__ import annotations

import math
from unittest import mock

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import OsqpSettings
from dancempc.correctors.backends import osqp_
from dancempc.correctors.backends.osqp_ import _ActiveSetPolish
from dancempc.correctors.backends.polish_native import native_polish_reason
from tests.test_osqp_polish import RATE_QPS, _push_and_release, _rate_limited_qp

REASON = native_polish_reason()
needs_native = pytest.mark.skipif(REASON is not None, reason=f"no native polish: {REASON}")

ATOL = 1e-9


def _pair(H, A, eq, soft, rounds, max_drops):
    """The NumPy polish and the C one on the same problem (constant A)."""
    python = _ActiveSetPolish(H, A.copy(), False, eq, soft, rounds, max_drops, call="python")
    native = _ActiveSetPolish(H, A.copy(), False, eq, soft, rounds, max_drops, call="native")
    assert python.native is None and native.native is not None and native.call == "native"
    return python, native


def _numpy_factorisations(polish: _ActiveSetPolish, *args) -> tuple[object, int]:
    """The NumPy polish's answer and how many times it factored (``dposv`` calls)."""
    calls = []
    real = osqp_.dposv

    def counting(S, b):
        calls.append(S.shape[0])
        return real(S, b)

    with mock.patch.object(osqp_, "dposv", counting):
        got = polish.solve(*args)
    return got, len(calls)


def _assert_same(a, b) -> None:
    assert (a is None) == (b is None)
    if a is None:
        return
    np.testing.assert_allclose(b[0], a[0], rtol=0, atol=ATOL)
    np.testing.assert_allclose(b[2], a[2], rtol=0, atol=ATOL)
    assert math.isclose(b[1], a[1], rel_tol=0, abs_tol=ATOL) or (
        math.isnan(a[1]) and math.isnan(b[1])
    )


def _assert_kkt(H, q, A, lo, up, got) -> None:
    """``got`` is the QP's solution, checked from scratch: feasible, stationary, complementary
    (tolerances as in tests/test_osqp_polish.py), and DAQP's unique primal solution to 1e-6."""
    z, _, y = got
    Az = A @ z
    assert np.all(Az <= up + 1e-9) and np.all(Az >= lo - 1e-9)
    np.testing.assert_allclose(H @ z + q + A.T @ y, 0.0, atol=1e-8)
    assert np.all(y[Az < up - 1e-7] <= 1e-9) and np.all(y[Az > lo + 1e-7] >= -1e-9)
    m = A.shape[0]
    x_ref, _, flag, _ = daqp.solve(
        H, q, A, up.copy(), lo.copy(), np.zeros(m, dtype=np.int32), primal_tol=1e-9
    )
    assert flag == 1
    np.testing.assert_allclose(z, x_ref, rtol=0, atol=1e-6)


@needs_native
@settings(max_examples=300, deadline=None)
@given(
    **RATE_QPS,
    n_eq=st.integers(0, 2),
    rounds=st.integers(0, 25),
    soft_seed=st.integers(0, 2**16),
)
def test_the_c_polish_certifies_what_numpy_certifies(
    n, level, noise, limit, bounds, dup, warm, n_eq, rounds, soft_seed
):
    """Rate-limited tracking QPs (equality rows, any soft rows, cold and random warm starts, any
    round limit). Whatever the C polish returns is the QP's solution (checked from scratch).
    Without dependent rows it decides as NumPy does and returns NumPy's point and multipliers.
    With dependent rows (``dup``, or ``bounds``, whose first row repeats the first rate row)
    the multipliers are not unique and a last-bit difference of ``A z`` may pick other rows, so
    only the primal solution (unique: H is positive definite) must agree."""
    target = level + 0.5 * np.asarray(noise[:n])
    H, q, A, lo, up = _rate_limited_qp(n, target, limit, bounds, dup)
    m = A.shape[0]
    eq = np.zeros(m, bool)
    eq[:n_eq] = True
    lo = np.where(eq, up, lo)  # an equality row: l = u
    rng = np.random.default_rng(soft_seed)
    soft = rng.random(m) < 0.5
    python, native = _pair(H, A, eq, soft, rounds, m)
    x0 = rng.standard_normal(n) if warm else np.zeros(n)
    y0 = rng.standard_normal(m) if warm else np.zeros(m)
    a, factored = _numpy_factorisations(python, q, lo, up, x0, y0.copy())
    b = native.solve(q, lo, up, x0, y0.copy())
    assert native.native is not None
    assert native.native.factorisations <= m + rounds + 2  # max_drops m, then the rounds
    if b is not None:
        _assert_kkt(H, q, A, lo, up, b)
    if not (dup or bounds):  # the same rounds: the same guesses, corrections and factorisations
        _assert_same(a, b)
        assert native.native.factorisations == factored
    elif a is not None and b is not None:
        np.testing.assert_allclose(b[0], a[0], rtol=0, atol=1e-7)


@needs_native
@settings(max_examples=100, deadline=None)
@given(
    n=st.integers(4, 24),
    copies=st.integers(1, 6),
    max_drops=st.integers(0, 40),
    level=st.floats(1.0, 3.0),
    rounds=st.sampled_from([0, 25]),
)
def test_dependent_rows_cost_the_c_polish_at_most_max_drops_factorisations(
    n, copies, max_drops, level, rounds
):
    """tests/test_osqp_polish.py's bound on factorisations holds for the C rounds too; with
    ``max_drops`` at least the dependent rows it certifies, and the point is the solution."""
    D = np.eye(n) - np.eye(n, k=-1)
    H = 2.0 * (np.eye(n) + 0.01 * D.T @ D)
    q = -2.0 * np.full(n, level)
    A = np.vstack([D] * (copies + 1))
    m = A.shape[0]
    up = np.full(m, 0.1)
    python, native = _pair(H, A, np.zeros(m, bool), np.ones(m, bool), rounds, max_drops)
    args = (q, -up, up, np.zeros(n), np.full(m, 1.0))
    got = native.solve(*args)
    assert native.native is not None
    # each drop refactors; then at most rounds + 1 rounds (with their own drops) are left
    assert native.native.factorisations <= max_drops + rounds + 2
    if max_drops >= copies * n and rounds:  # as the NumPy polish does
        assert got is not None
    if got is not None:
        _assert_kkt(H, q, A, -up, up, got)
    reference = python.solve(*args)
    if got is not None and reference is not None:
        np.testing.assert_allclose(got[0], reference[0], rtol=0, atol=1e-7)


@needs_native
@pytest.mark.parametrize("where", ["q", "l", "u", "x", "y"])
def test_non_finite_inputs_give_the_same_verdict(where: str) -> None:
    """A NaN anywhere in the data: both give up, or both return the same (non-finite) point,
    which the backend then refuses (``np.isfinite`` check in _Instance.solve)."""
    n = 8
    H, q, A, lo, up = _rate_limited_qp(n, np.full(n, 2.0), 0.2, True, False)
    m = A.shape[0]
    python, native = _pair(H, A, np.zeros(m, bool), np.ones(m, bool), 25, m)
    data = {"q": q, "l": lo, "u": up, "x": np.zeros(n), "y": np.zeros(m)}
    data[where] = data[where].copy()
    data[where][1] = np.nan
    a = python.solve(data["q"], data["l"], data["u"], data["x"], data["y"])
    b = native.solve(data["q"], data["l"], data["u"], data["x"], data["y"])
    assert (a is None) == (b is None)
    if a is not None and b is not None:
        np.testing.assert_array_equal(np.isfinite(a[0]), np.isfinite(b[0]))
        np.testing.assert_allclose(b[0], a[0], rtol=0, atol=ATOL, equal_nan=True)


@needs_native
def test_the_mpc_closed_loop_is_the_same_with_either_polish() -> None:
    """Push, release and the return to the music (where tens of rows switch for tens of ticks):
    every tick's inputs within 1e-9 of the NumPy polish's, every tick certified without ADMM."""
    rounds = OsqpSettings().polish_rounds
    c_native, native = _push_and_release(rounds, 180, "native")
    c_python, python = _push_and_release(rounds, 180, "python")
    assert c_native.backend.backend.polish_call == "native"
    assert c_python.backend.backend.polish_call == "python"
    assert len(native) == len(python) == 180
    for (_, a), (_, b) in zip(python, native, strict=True):
        np.testing.assert_allclose(b.inputs, a.inputs, rtol=0, atol=ATOL)
        assert (b.iterations, b.status, b.raw_status) == (a.iterations, a.status, a.raw_status)
    assert all(sol.iterations == 0 for _, sol in native)


def test_polish_call_native_needs_a_constant_a() -> None:
    """A varying ``A`` (heading ``plan``, a floor) has no precomputed Schur matrices: native is
    refused with the reason, auto quietly keeps NumPy, and an unknown call names the allowed."""
    n = 5
    H, _, A, _, _ = _rate_limited_qp(n, np.zeros(n), 0.3, False, False)
    m = A.shape[0]
    eq, soft = np.zeros(m, bool), np.ones(m, bool)
    with pytest.raises(RuntimeError, match="constant A"):
        _ActiveSetPolish(H, A, True, eq, soft, 25, m, call="native")
    assert _ActiveSetPolish(H, A, True, eq, soft, 25, m, call="auto").call == "python"
    with pytest.raises(ValueError, match="'auto', 'python', 'native'"):
        _ActiveSetPolish(H, A, False, eq, soft, 25, m, call="c")  # type: ignore[arg-type]


def test_without_a_native_polish_auto_keeps_numpy_and_native_says_why(monkeypatch) -> None:
    """No compiler (or no SciPy LAPACK capsule): ``auto`` runs NumPy, ``native`` raises the
    reason."""
    monkeypatch.setattr(osqp_, "native_polish_reason", lambda: "no C compiler (test)")
    n = 5
    H, _, A, _, _ = _rate_limited_qp(n, np.zeros(n), 0.3, False, False)
    m = A.shape[0]
    eq, soft = np.zeros(m, bool), np.ones(m, bool)
    assert _ActiveSetPolish(H, A, False, eq, soft, 25, m, call="auto").native is None
    with pytest.raises(RuntimeError, match="no C compiler"):
        _ActiveSetPolish(H, A, False, eq, soft, 25, m, call="native")
