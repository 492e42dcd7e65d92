"""The OSQP backend's certified polish as one C call (``solver.osqp.polish_call``).

:class:`~dancempc.correctors.backends.osqp_._ActiveSetPolish` guesses the active set of
``min 0.5 z'Hz + q'z  s.t.  l <= A z <= u`` from a warm start, solves the equality-constrained
QP on the Schur complement ``S = A_a H^-1 A_a'`` and corrects the guess by primal-dual active-set
rounds until the KKT conditions hold. In NumPy each round is a dozen array operations (~50 us at
30 active rows here); the release of a push takes 2-3 rounds a tick for tens of ticks, and up to
14 on the release tick itself, which made OSQP's p99 tick about 4x its median (issue 13).

:class:`NativePolish` runs the same rounds in C, on the same precomputed matrices (``G = [H^-1;
A H^-1]`` and ``M = A H^-1 A'``, constant ``A`` only), and factors ``S`` with the same LAPACK
routine SciPy's ``scipy.linalg.lapack.dposv`` calls (its address taken from
:mod:`scipy.linalg.cython_lapack`), so the decisions (which row is dependent, which multiplier
has the wrong sign) are NumPy's: the factorisation's inputs are the same numbers, and only the
matrix-vector products' summation order differs (last-bit differences; tests/test_polish_native.py
checks the two agree on random QPs and on the MPC's own ticks).

The C source is compiled once by the system compiler and cached like the tick map
(:func:`~dancempc.jit.compile_source`). :func:`native_polish_reason` says why it
cannot be used (no compiler, no SciPy LAPACK capsule); ``polish_call: auto`` then keeps NumPy.
"""

from __future__ import annotations

import ctypes
import logging
from typing import Any

import numpy as np

__all__ = ["NativePolish", "native_polish_reason"]

logger = logging.getLogger(__name__)

_SOURCE = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>

typedef void (*dposv_t)(char *, int *, int *, double *, int *, double *, int *, int *);

typedef struct {
    int n, m, rounds, max_drops, any_eq, factorisations;
    double tol;
    const double *AT;           /* n x m, row-major: A' */
    const double *GT;           /* n x (n + m), row-major: [H^-1; A H^-1]' */
    const double *AH;           /* m x n, row-major: A H^-1 */
    const double *M;            /* m x m, row-major: A H^-1 A' */
    const unsigned char *eq;    /* m */
    const unsigned char *soft;  /* m */
    void *dposv;
    /* inputs of a call */
    const double *q, *l, *u, *x, *y;
    /* outputs */
    double *z, *y_all, *soft_mult;
    /* work */
    double *GQ, *rhs_u, *rhs_l, *freev, *u_tol, *l_tol, *Az, *S, *lam;
    unsigned char *upper, *lower, *over, *under, *wrong, *up;
    int *act;
    uint64_t *seen;
} dmpc_polish;

static void unconstrained(const dmpc_polish *p)
{
    int c;
    for (c = 0; c < p->n; ++c) p->z[c] = -p->GQ[c];
    memset(p->y_all, 0, sizeof(double) * (size_t)p->m);
    *p->soft_mult = 0.0;
}

static int check_free(const dmpc_polish *p)
{
    /* over, under of the unconstrained point; 1 if neither has a row */
    int i, any = 0;
    for (i = 0; i < p->m; ++i) {
        p->over[i] = p->freev[i] > p->u_tol[i];
        p->under[i] = p->freev[i] < p->l_tol[i];
        any |= p->over[i] | p->under[i];
    }
    return !any;
}

/* 1: certified (z, y_all, soft_mult written); 0: no certificate */
int dmpc_polish_solve(dmpc_polish *p)
{
    const int n = p->n, m = p->m;
    const double tol = p->tol;
    dposv_t dposv = (dposv_t)p->dposv;
    int i, j, c, k, any_active = 0, rounds = 0, steps = 0, drops = 0, n_seen = 0;
    int one = 1, info = 0;
    char uplo = 'U';

    p->factorisations = 0;
    /* G q and A x column by column (the transposes are stored): loops the compiler vectorises */
    memset(p->GQ, 0, sizeof(double) * (size_t)(n + m));
    memset(p->Az, 0, sizeof(double) * (size_t)m);
    for (c = 0; c < n; ++c) {
        const double qc = p->q[c], xc = p->x[c];
        const double *gcol = p->GT + (size_t)c * (n + m), *acol = p->AT + (size_t)c * m;
        double *gq = p->GQ, *ax = p->Az;
        for (i = 0; i < n + m; ++i) gq[i] += gcol[i] * qc;
        for (i = 0; i < m; ++i) ax[i] += acol[i] * xc;
    }
    for (i = 0; i < m; ++i) {
        const double ax = p->Az[i];
        p->upper[i] = p->u[i] - ax < p->y[i];
        p->lower[i] = ax - p->l[i] < -p->y[i];
        any_active |= p->upper[i] | p->lower[i];
        p->u_tol[i] = p->u[i] + tol;
        p->l_tol[i] = p->l[i] - tol;
        p->freev[i] = -p->GQ[n + i];
        p->rhs_u[i] = -(p->u[i] + p->GQ[n + i]);
        p->rhs_l[i] = -(p->l[i] + p->GQ[n + i]);
    }
    if (!(any_active || p->any_eq)) {
        if (check_free(p)) {
            unconstrained(p);
            return 1;
        }
        memcpy(p->upper, p->over, (size_t)m);
        memcpy(p->lower, p->under, (size_t)m);
    } else {
        for (i = 0; i < m; ++i) {
            p->upper[i] |= p->eq[i];
            p->lower[i] &= !p->upper[i];
        }
    }
    while (rounds <= p->rounds && steps <= p->rounds + m) {
        int bad = 0, violated = 0;
        uint64_t key = 1469598103934665603ULL;
        ++steps;
        k = 0;
        for (i = 0; i < m; ++i)
            if (p->upper[i] | p->lower[i]) p->act[k++] = i;
        if (k == 0) {
            if (check_free(p)) {
                unconstrained(p);
                return 1;
            }
            memcpy(p->upper, p->over, (size_t)m);
            memcpy(p->lower, p->under, (size_t)m);
            continue;
        }
        for (j = 0; j < k; ++j) {
            const int a = p->act[j];
            p->up[j] = p->upper[a];
            p->lam[j] = p->up[j] ? p->rhs_u[a] : p->rhs_l[a];
            /* column-major S[i, j] = M[act_i, act_j] (what SciPy's wrapper hands LAPACK) */
            for (i = 0; i < k; ++i) p->S[(size_t)j * k + i] = p->M[(size_t)p->act[i] * m + a];
        }
        dposv(&uplo, &k, &one, p->S, &k, p->lam, &k, &info);
        ++p->factorisations;
        if (info > 0) {
            /* row info - 1 depends on the rows before it: leave it out, factor again */
            const int dependent = p->act[info - 1];
            if (++drops > p->max_drops) return 0;
            p->upper[dependent] = p->lower[dependent] = 0;
            continue;
        }
        if (info != 0) return 0;
        ++rounds;
        for (i = 0; i < m; ++i) p->Az[i] = 0.0;
        for (j = 0; j < k; ++j) {
            const double lj = p->lam[j];
            const double *mrow = p->M + (size_t)p->act[j] * m;
            double *az = p->Az;
            for (i = 0; i < m; ++i) az[i] += lj * mrow[i];
        }
        for (i = 0; i < m; ++i) {
            const double az = p->freev[i] - p->Az[i];
            p->over[i] = az > p->u_tol[i];
            p->under[i] = az < p->l_tol[i];
            violated |= p->over[i] | p->under[i];
        }
        for (j = 0; j < k; ++j) {
            const double lj = p->lam[j];
            if (p->any_eq)
                p->wrong[j] = p->up[j] ? (lj < -tol) && !p->eq[p->act[j]] : lj > tol;
            else
                p->wrong[j] = p->up[j] ? -lj > tol : lj > tol;
            bad |= p->wrong[j];
        }
        if (!(bad || violated)) {
            double worst = 0.0;
            for (c = 0; c < n; ++c) p->z[c] = 0.0;
            for (j = 0; j < k; ++j) {
                const double lj = p->lam[j];
                const double *ah = p->AH + (size_t)p->act[j] * n;
                double *z = p->z;
                for (c = 0; c < n; ++c) z[c] += ah[c] * lj;
            }
            for (c = 0; c < n; ++c) p->z[c] = -p->GQ[c] - p->z[c];
            memset(p->y_all, 0, sizeof(double) * (size_t)m);
            for (j = 0; j < k; ++j) {
                const double a = fabs(p->lam[j]);
                p->y_all[p->act[j]] = p->lam[j];
                /* NumPy's max: a NaN wins */
                if (p->soft[p->act[j]] && (isnan(a) || a > worst)) worst = a;
            }
            *p->soft_mult = worst;
            return 1;
        }
        /* the active set and its sides: seen before, the corrections cycle */
        for (j = 0; j < k; ++j) {
            key ^= (uint64_t)(p->act[j] * 2 + p->up[j]);
            key *= 1099511628211ULL;
        }
        key ^= (uint64_t)k;
        key *= 1099511628211ULL;
        for (i = 0; i < n_seen; ++i)
            if (p->seen[i] == key) return 0;
        p->seen[n_seen++] = key;
        if (bad)
            for (j = 0; j < k; ++j)
                if (p->wrong[j]) p->upper[p->act[j]] = p->lower[p->act[j]] = 0;
        for (i = 0; i < m; ++i) {
            p->upper[i] |= p->over[i];
            p->lower[i] |= p->under[i];
        }
    }
    return 0;
}
"""


class _Polish(ctypes.Structure):
    _fields_ = [
        ("n", ctypes.c_int),
        ("m", ctypes.c_int),
        ("rounds", ctypes.c_int),
        ("max_drops", ctypes.c_int),
        ("any_eq", ctypes.c_int),
        ("factorisations", ctypes.c_int),
        ("tol", ctypes.c_double),
        *((name, ctypes.c_void_p) for name in ("AT", "GT", "AH", "M", "eq", "soft", "dposv")),
        *((name, ctypes.c_void_p) for name in ("q", "l", "u", "x", "y")),
        *((name, ctypes.c_void_p) for name in ("z", "y_all", "soft_mult")),
        *(
            (name, ctypes.c_void_p)
            for name in ("GQ", "rhs_u", "rhs_l", "freev", "u_tol", "l_tol", "Az", "S", "lam")
        ),
        *(
            (name, ctypes.c_void_p)
            for name in ("upper", "lower", "over", "under", "wrong", "up", "act", "seen")
        ),
    ]


def _dposv_address() -> int:
    """The address of the LAPACK ``dposv`` SciPy's own wrappers call (its Cython capsule)."""
    import scipy.linalg.cython_lapack as cython_lapack

    capsule = cython_lapack.__pyx_capi__["dposv"]
    api = ctypes.pythonapi
    api.PyCapsule_GetName.restype = ctypes.c_char_p
    api.PyCapsule_GetName.argtypes = [ctypes.py_object]
    api.PyCapsule_GetPointer.restype = ctypes.c_void_p
    api.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    address = api.PyCapsule_GetPointer(capsule, api.PyCapsule_GetName(capsule))
    if not address:
        raise RuntimeError("scipy.linalg.cython_lapack has no dposv")
    return int(address)


def _library() -> Any:
    """The compiled polish (loaded once a process; the build itself is cached on disk)."""
    from dancempc.jit import load_checked

    lib = load_checked("dmpc_polish", _SOURCE, ("-O3",))
    lib.dmpc_polish_solve.restype = ctypes.c_int
    lib.dmpc_polish_solve.argtypes = [ctypes.c_void_p]
    return lib


def native_polish_reason() -> str | None:
    """Why the native polish cannot run here (None: it can)."""
    try:
        _dposv_address()
        _library()
    except (RuntimeError, ImportError, KeyError, AttributeError, OSError) as error:
        return str(error) or type(error).__name__
    return None


class NativePolish:
    """:meth:`_ActiveSetPolish.solve` for a constant ``A``, in one C call (module docstring).

    ``G`` is ``[H^-1; A H^-1]`` and ``M`` is ``A H^-1 A'``, both as the NumPy polish computes them
    (so both paths share their numbers); ``eq``/``soft`` mark the equality and soft rows.
    """

    def __init__(
        self,
        A: np.ndarray,
        G: np.ndarray,
        M: np.ndarray,
        eq: np.ndarray,
        soft: np.ndarray,
        rounds: int,
        max_drops: int,
        tol: float,
    ) -> None:
        m, n = A.shape
        if G.shape != (n + m, n) or M.shape != (m, m) or eq.shape != (m,) or soft.shape != (m,):
            raise ValueError(
                f"NativePolish: A {A.shape}, G {G.shape}, M {M.shape}, eq {eq.shape}, "
                f"soft {soft.shape} do not fit (need G (n + m, n), M (m, m), eq and soft (m,))"
            )
        self._lib = _library()
        f64 = np.float64

        def floats(size: int) -> np.ndarray:
            return np.zeros(size, dtype=f64)

        def flags(size: int) -> np.ndarray:
            return np.zeros(size, dtype=np.uint8)

        self._keep: dict[str, np.ndarray] = {
            "AT": np.ascontiguousarray(A.T, dtype=f64),
            "GT": np.ascontiguousarray(G.T, dtype=f64),
            "AH": np.ascontiguousarray(G[n:], dtype=f64),
            "M": np.ascontiguousarray(M, dtype=f64),
            "eq": np.ascontiguousarray(eq, dtype=np.uint8),
            "soft": np.ascontiguousarray(soft, dtype=np.uint8),
            "q": floats(n),
            "l": floats(m),
            "u": floats(m),
            "x": floats(n),
            "y": floats(m),
            "z": floats(n),
            "y_all": floats(m),
            "soft_mult": floats(1),
            "GQ": floats(n + m),
            **{name: floats(m) for name in ("rhs_u", "rhs_l", "freev", "u_tol", "l_tol", "Az")},
            "S": floats(m * m),
            "lam": floats(m),
            **{name: flags(m) for name in ("upper", "lower", "over", "under", "wrong", "up")},
            "act": np.zeros(m, dtype=np.intc),
            "seen": np.zeros(rounds + m + 2, dtype=np.uint64),
        }
        k = self._keep
        self._struct = _Polish(
            n,
            m,
            int(rounds),
            int(max_drops),
            int(bool(np.any(eq))),
            0,
            float(tol),
            dposv=_dposv_address(),
            **{name: arr.ctypes.data for name, arr in k.items()},
        )
        self._address = ctypes.addressof(self._struct)
        self._q, self._l, self._u, self._x, self._y = k["q"], k["l"], k["u"], k["x"], k["y"]
        self._z, self._y_all, self._soft_mult = k["z"], k["y_all"], k["soft_mult"]
        self._solve = self._lib.dmpc_polish_solve

    @property
    def factorisations(self) -> int:
        """How many times the last :meth:`solve` factored ``S`` (LAPACK ``dposv`` calls)."""
        return int(self._struct.factorisations)

    def solve(
        self,
        q: np.ndarray,
        l: np.ndarray,  # noqa: E741 - OSQP's name for the lower bound
        u: np.ndarray,
        x: np.ndarray,
        y: np.ndarray,
    ) -> tuple[np.ndarray, float, np.ndarray] | None:
        """The certified solution, its largest |soft-row multiplier| and every multiplier.

        As :meth:`~dancempc.correctors.backends.osqp_._ActiveSetPolish.solve` (new arrays; None
        when no certified point was found).
        """
        np.copyto(self._q, q)
        np.copyto(self._l, l)
        np.copyto(self._u, u)
        np.copyto(self._x, x)
        np.copyto(self._y, y)
        if not self._solve(self._address):
            return None
        return self._z.copy(), float(self._soft_mult[0]), self._y_all.copy()
