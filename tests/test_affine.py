"""The form's affine map in C (``dancempc.correctors.affine``) against CasADi's own product.

Agreement with an independent implementation, to the bit: for hypothesis-drawn sparse matrices
(empty rows and columns, explicit zeros, signed zeros, values over 30 decades, ragged rows of
every length modulo the four-row blocks) :class:`CompiledAffine` gives what CasADi's compiled
``mtimes(J, r) + c`` gives (the code the tick map ran the product in before), and the compiled
tick map, which now leaves the product to it, writes the QP data the SX machine's map (product
inside) writes, bit for bit, at N = 25 and N = 100; DAQP's one-call step agrees with the map's
separate calls (tests/test_daqp_native.py) and every golden run is unchanged.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import jit
from dancempc.config import DriveConfig, MpcConfig, SolverConfig
from dancempc.correctors.affine import CompiledAffine
from dancempc.correctors.mpc import MpcCorrector
from dancempc.correctors.tickmap import compile_function
from dancempc.robot.drive import Drive

pytestmark = pytest.mark.skipif(jit._compiler() is None, reason="no C compiler")


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.int64)


def _casadi_product(J: sp.csc_matrix) -> ca.Function:
    """CasADi's generated ``mtimes(J, r) + c`` (as in the tick map), compiled, J an input."""
    sparsity = ca.Sparsity(J.shape[0], J.shape[1], J.indptr.tolist(), J.indices.tolist())
    J_mx = ca.MX.sym("J", sparsity)
    r = ca.MX.sym("r", J.shape[1])
    c = ca.MX.sym("c", J.shape[0])
    return ca.Function("affine_ref", [r, J_mx, c], [ca.mtimes(J_mx, r) + c])


_VALUE = st.one_of(
    st.floats(-1e15, 1e15, allow_nan=False, allow_infinity=False, allow_subnormal=False),
    st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e-15, 3.0]),
)


@st.composite
def problems(draw: st.DrawFn) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
    m = draw(st.integers(1, 23))
    n = draw(st.integers(1, 17))
    mask = np.array(draw(st.lists(st.booleans(), min_size=m * n, max_size=m * n))).reshape(m, n)
    values = np.array(draw(st.lists(_VALUE, min_size=m * n, max_size=m * n))).reshape(m, n)
    mask[draw(st.integers(0, m - 1)), draw(st.integers(0, n - 1))] = True  # (CasADi drops
    # the product of a J without a nonzero: the tick map has no affine map then)
    rows, cols = np.nonzero(mask)
    J = sp.csc_matrix((values[rows, cols], (rows, cols)), shape=(m, n))  # zeros kept
    J.sort_indices()
    r = np.array(draw(st.lists(_VALUE, min_size=n, max_size=n)))
    c = np.array(draw(st.lists(_VALUE, min_size=m, max_size=m)))
    return J, r, c


def _dm(J: sp.csc_matrix) -> ca.DM:
    return ca.DM(ca.Sparsity(*J.shape, J.indptr.tolist(), J.indices.tolist()), J.data)


def _ours(J: sp.csc_matrix, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    out = np.full(J.shape[0], np.nan)
    CompiledAffine(J, c, r.copy(), out)()
    return out


@settings(max_examples=200, deadline=None)
@given(problems())
def test_the_product_is_casadis_to_the_bit(problem: tuple[sp.csc_matrix, np.ndarray, np.ndarray]):
    """Against CasADi's virtual machine (the same sums as its generated code: next test)."""
    J, r, c = problem
    expected = np.asarray(_casadi_product(J)(r, _dm(J), c)).ravel()
    assert np.array_equal(_bits(_ours(J, r, c)), _bits(expected))


def test_the_product_is_casadis_generated_codes_to_the_bit() -> None:
    """Against the compiled generated code (the tick map's before), on a large ragged J."""
    rng = np.random.default_rng(9912)
    m, n = 203, 61
    dense = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-8, 8, size=(m, n))
    dense[rng.uniform(size=(m, n)) < 0.8] = 0.0
    dense[7] = 0.0  # an empty row
    J = sp.csc_matrix(dense)
    J.sort_indices()
    compiled = compile_function(_casadi_product(J))
    for _ in range(5):
        r = rng.normal(size=n) * 10.0 ** rng.uniform(-5, 5, size=n)
        c = rng.normal(size=m)
        c[7] = -0.0
        expected = np.asarray(compiled(r, _dm(J), c)).ravel()
        assert np.array_equal(_bits(_ours(J, r, c)), _bits(expected))


def test_it_reads_and_writes_in_place() -> None:
    J = sp.csr_matrix(np.array([[1.0, 2.0], [0.0, 0.0], [0.0, 3.0]]))
    x, out, c = np.zeros(2), np.zeros(3), np.array([0.5, -1.0, 0.0])
    affine = CompiledAffine(J, c, x, out)
    x[:] = (1.0, 2.0)
    affine()
    assert out.tolist() == [5.5, -1.0, 6.0]
    with pytest.raises(ValueError, match="x must be"):
        CompiledAffine(J, c, np.zeros(3), out)
    with pytest.raises(ValueError, match="c must have shape"):
        CompiledAffine(J, np.zeros(2), x, out)


@pytest.mark.parametrize("horizon", [25, 100])
def test_the_compiled_map_writes_the_sx_maps_data(horizon: int) -> None:
    """The compiled tick map (product in C) and the SX machine's (product in the function)."""
    dt, drive = 0.02, Drive(DriveConfig())
    config = MpcConfig(horizon=horizon)

    class Line:
        duration_s = 60.0

        def pose(self, t: float | np.ndarray) -> np.ndarray:
            t = np.asarray(t, dtype=float)
            return np.stack([0.3 * t, 0.1 * np.sin(t), 0.2 * t], axis=-1)

        def velocity(self, t: float | np.ndarray) -> np.ndarray:
            t = np.asarray(t, dtype=float)
            return np.stack([0.3 + 0.0 * t, 0.1 * np.cos(t), 0.2 + 0.0 * t], axis=-1)

    maps = []
    for mode in ("compiled", "casadi"):
        solver = SolverConfig(backend="daqp", time_budget_s=10.0, tick_map=mode)  # type: ignore[arg-type]
        tm = MpcCorrector(config, solver, Line(), drive, dt)._tick_map
        assert tm is not None and tm.form is not None
        maps.append(tm)
    compiled, vm = maps
    assert compiled.affine is not None and vm.affine is None
    rng = np.random.default_rng(9911)
    for _ in range(20):
        raw = rng.normal(0.0, 1.0, compiled.n_raw) * 10.0 ** rng.uniform(-3, 2, compiled.n_raw)
        for tm in maps:
            tm.raw[:] = raw
            tm.evaluate()
        for key in ("q", "l", "u"):
            assert np.array_equal(
                _bits(getattr(compiled.form, key)), _bits(getattr(vm.form, key))
            ), key
        assert np.array_equal(_bits(compiled.R), _bits(vm.R))
