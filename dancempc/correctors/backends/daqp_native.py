"""DAQP through its own C API: the warm-started workspace without daqp.Model's Python layer.

:class:`~dancempc.correctors.backends.daqp_.DaqpBackend` updates the cost and the bounds and
solves every tick. Through ``daqp.Model`` that is two Python calls that convert three arrays and
build a result dict and two array copies each tick. :class:`NativeDaqp` makes the same DAQP calls
(``daqp_native.c``: ``setup_daqp_main``, ``daqp_set_soft_weights``, ``daqp_update_ldp``,
``daqp_solve``, in ``daqp.Model``'s order and with its masks) from C, on the QP form's own
buffers, through one :mod:`ctypes` call per tick.

The shim is compiled with DAQP's released C sources -- the ``daqp`` source distribution of the
installed version, with the compiler flags of DAQP's own ``setup.py`` -- into one shared library,
cached like the tick map (:func:`~dancempc.jit.jit_directory`, keyed by a hash of
every source and the compiler). The sources are found at ``$DANCEMPC_DAQP_SRC`` (a directory
with ``include/api.h`` and ``src/``), else ``<sys.prefix>/share/dancempc/daqp-<version>/csrc``,
where ``make`` puts them (``dancempc daqp-sources fetch``, :mod:`dancempc.daqp_cli`: pip
downloads the source distribution). Without sources or a compiler, ``solver.daqp_call: auto``
uses ``daqp.Model`` (logged); tests/test_daqp_native.py checks both give the same solutions.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import subprocess
import sys
import tarfile
import tempfile
from importlib import metadata
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from dancempc.clock import one_blas_thread
from dancempc.correctors.affine import CompiledAffine
from dancempc.correctors.tickmap import CCall
from dancempc.jit import _compiler, build_library

__all__ = [
    "DAQP_SOURCES_ENV",
    "NativeDaqp",
    "NativeStep",
    "daqp_source_dir",
    "fetch_sources",
    "native_library",
    "native_unavailable",
]

logger = logging.getLogger(__name__)

DAQP_SOURCES_ENV = "DANCEMPC_DAQP_SRC"
"""Environment variable naming DAQP's C source directory (``include/``, ``src/``)."""

_SHIM = Path(__file__).with_name("daqp_native.c")
_FLAGS = (
    # DAQP's own setup.py: the same arithmetic as the daqp extension module
    "-O3",
    "-DPROFILING",
    "-fassociative-math",
    "-fno-signed-zeros",
    "-fno-trapping-math",
    "-fPIC",
    "-shared",
)
_HOST_FLAGS = ("-march=native",)
"""Also for this machine's vector units (AVX2 and FMA on the benchmark machine): DAQP's dense
``m n`` loops (the update of ``d``, the solve's constraint checks) are most of a tick at large N
(update + solve 290 -> 180 µs at N = 100; docs/mpc.md). Results then differ from the ``daqp``
extension's in the last bits (fused multiply-adds, wider reductions). The library's hash covers
the CPU (:func:`_host_cpu`), so a cache shared between machines never loads one built for
another; where the compiler refuses the flag, the library is built without it (logged)."""
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
_INT_P = ctypes.POINTER(ctypes.c_int)


def _daqp_version() -> str:
    return metadata.version("daqp")


def _default_source_dir() -> Path:
    return Path(sys.prefix) / "share" / "dancempc" / f"daqp-{_daqp_version()}" / "csrc"


def daqp_source_dir() -> Path | None:
    """DAQP's C sources (``$DANCEMPC_DAQP_SRC``, else the installed copy), None if absent."""
    env = os.environ.get(DAQP_SOURCES_ENV)
    path = Path(env) if env else _default_source_dir()
    if (path / "include" / "api.h").is_file() and (path / "src").is_dir():
        return path
    return None


def native_unavailable() -> str | None:
    """Why the native path cannot be built here (None: it can)."""
    if _compiler() is None:
        return "no C compiler (set $CC or install cc)"
    if daqp_source_dir() is None:
        where = os.environ.get(DAQP_SOURCES_ENV) or str(_default_source_dir())
        return f"no DAQP C sources at {where} (make installs them: dancempc daqp-sources fetch)"
    return None


def _host_cpu() -> str:
    """The CPU's identity for the library's hash: model and instruction-set flags."""
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        text = ""
    keys = ("model name", "flags", "Features", "CPU part", "CPU implementer")
    lines = [ln for ln in text.split("\n\n", 1)[0].splitlines() if ln.split(":")[0].strip() in keys]
    return "\n".join([platform.machine(), platform.processor(), *lines])


def native_library(source_dir: Path | None = None) -> Path:
    """The compiled shim + DAQP library (built once, cached by a hash of the sources).

    Raises RuntimeError if there is no compiler, no sources or the build fails.
    """
    reason = native_unavailable() if source_dir is None else None
    if reason is not None:
        raise RuntimeError(f"DAQP native path unavailable: {reason}")
    src = source_dir if source_dir is not None else daqp_source_dir()
    cc = _compiler()
    assert src is not None and cc is not None
    sources = [_SHIM, *sorted((src / "src").glob("*.c"))]
    include = f"-I{src / 'include'}"
    error: RuntimeError | None = None
    for host in (_HOST_FLAGS, ()):
        flags = (*_FLAGS, *host)
        digest = hashlib.sha256(cc.encode() + " ".join(flags).encode())
        if host:
            digest.update(_host_cpu().encode())
        for path in [*sources, *sorted((src / "include").glob("*.h"))]:
            digest.update(path.name.encode() + path.read_bytes())
        arguments = [*flags, include, *map(str, sources), "-lm"]

        def args(tmp: Path, arguments: list[str] = arguments) -> list[str]:
            return arguments

        try:
            return build_library(
                f"dancempc_daqp_{digest.hexdigest()[:20]}",
                args,
                "the DAQP library (DAQP's C sources and the dancempc shim)",
            )
        except RuntimeError as failed:
            if error is None:
                logger.info("the DAQP library without %s: %s", " ".join(host), failed)
            error = failed
    assert error is not None
    raise error


_LOADED: dict[Path, ctypes.CDLL] = {}


def _load(lib: Path) -> ctypes.CDLL:
    if lib not in _LOADED:
        dll = ctypes.CDLL(str(lib))
        dll.dmpc_daqp_new.restype = ctypes.c_void_p
        # n, m, H, f, A, bupper, blower, sense, rho, w, iter_limit, shift, flag
        dll.dmpc_daqp_new.argtypes = [
            *[ctypes.c_int] * 2,
            *[_DOUBLE_P] * 5,
            _INT_P,
            *[_DOUBLE_P] * 2,
            ctypes.c_int,
            ctypes.c_void_p,
            _INT_P,
        ]
        dll.dmpc_shift_size.restype = ctypes.c_int
        dll.dmpc_shift_size.argtypes = []
        if dll.dmpc_shift_size() != ctypes.sizeof(_Shift):
            raise RuntimeError("daqp_native.c's dmpc_shift is not its module's _Shift")
        dll.dmpc_daqp_solve.restype = ctypes.c_int
        # handle, update_A, x, lam, info, iterations
        dll.dmpc_daqp_solve.argtypes = [ctypes.c_void_p, ctypes.c_int, *[_DOUBLE_P] * 3, _INT_P]
        dll.dmpc_daqp_bind.restype = None
        dll.dmpc_daqp_bind.argtypes = [ctypes.c_void_p, *[_DOUBLE_P] * 3, _INT_P]
        dll.dmpc_daqp_run.restype = ctypes.c_int
        dll.dmpc_daqp_run.argtypes = [ctypes.c_void_p, ctypes.c_int]
        dll.dmpc_step_run.restype = ctypes.c_int
        dll.dmpc_step_run.argtypes = [ctypes.c_void_p]
        dll.dmpc_daqp_free.restype = None
        dll.dmpc_daqp_free.argtypes = [ctypes.c_void_p]
        _LOADED[lib] = dll
    return _LOADED[lib]


class _Shift(ctypes.Structure):
    """``dmpc_shift`` (daqp_native.c)."""

    _fields_ = [
        ("n", ctypes.c_int),
        ("m", ctypes.c_int),
        ("nu", ctypes.c_int),
        *((name, ctypes.c_void_p) for name in ("Hinv", "f", "bu", "bl", "rowptr", "col", "val")),
        *((name, ctypes.c_void_p) for name in ("xu", "s", "bu_s", "bl_s")),
    ]


class Shift:
    """The QP moved to its unconstrained minimum for DAQP (``solver.daqp_shift``).

    ``x = y + xu``, ``xu = -H^-1 f``: DAQP, set up without a linear term, solves
    ``min 1/2 y'Hy`` subject to the bounds less ``A xu`` -- the same LDP (DAQP's ``u = R x + v``
    is ``R y``), without the two ``O(m n)`` products of every update (``v = R^-T f`` and
    ``d = b + M v``). ``A xu`` is ``Av s``: ``s`` the running sum of ``xu`` over the stages
    (``nu`` entries a stage) and ``Av = A S^-1`` (column block ``k``: ``A_k - A_(k+1)``), sparse
    when every row sees the inputs only through the velocities they add up to. Only for a
    constant ``A``.

    Parameters
    ----------
    H, A
        (n, n), (m, n) the QP's Hessian and constraint matrix (``A`` constant).
    f, bupper, blower
        The form's arrays, read at every solve (C-contiguous float64).
    nu
        Inputs per stage (``n`` a multiple of it).

    ``nnz_per_row`` is ``Av``'s density (the backend uses the shift when it is small).
    """

    def __init__(
        self,
        H: np.ndarray,
        A: np.ndarray,
        f: np.ndarray,
        bupper: np.ndarray,
        blower: np.ndarray,
        nu: int,
    ) -> None:
        n, m = H.shape[0], A.shape[0]
        if n % nu or A.shape[1] != n or f.shape != (n,):
            raise ValueError(f"inconsistent shapes: H {H.shape}, A {A.shape}, nu {nu}")
        # one BLAS thread: the same bits on any machine, and on a loaded one 7 ms of CPU at
        # N = 100 instead of 0.25 s (OpenBLAS's helper threads spinning)
        with one_blas_thread():
            Hinv = np.linalg.inv(H)
        self.Hinv = np.ascontiguousarray(0.5 * (Hinv + Hinv.T))
        Av = A.copy()
        Av[:, : n - nu] -= A[:, nu:]  # column block k: A_k - A_(k+1)
        csr = sp.csr_matrix(Av)
        self.nnz_per_row = csr.nnz / max(m, 1)
        self.rowptr = np.ascontiguousarray(csr.indptr, dtype=np.intc)
        self.col = np.ascontiguousarray(csr.indices, dtype=np.intc)
        self.val = np.ascontiguousarray(csr.data, dtype=np.float64)
        self.xu, self.s = np.zeros(n), np.zeros(n)
        self.bu_s, self.bl_s = np.zeros(m), np.zeros(m)
        self._inputs = (f, bupper, blower)
        self._struct = _Shift(
            n, m, nu,
            *(a.ctypes.data for a in (self.Hinv, f, bupper, blower, self.rowptr, self.col)),
            *(a.ctypes.data for a in (self.val, self.xu, self.s, self.bu_s, self.bl_s)),
        )  # fmt: skip
        self.address = ctypes.addressof(self._struct)


def _ptr(arr: np.ndarray, kind: type) -> object:
    return arr.ctypes.data_as(kind)


class NativeDaqp:
    """One DAQP workspace on caller-owned arrays: ``solve()`` = ``Model.update`` + ``solve``.

    ``H`` (n, n), ``A`` (m, n) C-contiguous; ``f`` (n), ``bupper``, ``blower`` (m) float64,
    ``sense`` (m) intc, ``rho``, ``w`` (m) the soft rows' weights (see ``DaqpBackend``). The
    arrays are read in place at every solve (write new data into them, do not rebind them) and
    are kept alive by this object. ``x`` (n) and ``lam`` (m) receive the solution.

    Raises RuntimeError if DAQP's set-up fails.
    """

    def __init__(
        self,
        H: np.ndarray,
        f: np.ndarray,
        A: np.ndarray,
        bupper: np.ndarray,
        blower: np.ndarray,
        sense: np.ndarray,
        rho: np.ndarray,
        w: np.ndarray,
        iter_limit: int,
        library: Path | None = None,
        shift: Shift | None = None,
    ) -> None:
        # the workspace's address, in a box a NativeStep reads it from (a reset makes a new one)
        self._box = ctypes.c_void_p(None)
        arrays = {"H": H, "f": f, "A": A, "bupper": bupper, "blower": blower, "rho": rho, "w": w}
        for name, arr in arrays.items():
            if arr.dtype != np.float64 or not arr.flags.c_contiguous:
                raise ValueError(f"{name} must be a C-contiguous float64 array")
        if sense.dtype != np.intc or not sense.flags.c_contiguous:
            raise ValueError("sense must be a C-contiguous intc array")
        n, m = f.size, bupper.size
        if H.shape != (n, n) or A.shape != (m, n) or blower.size != m or sense.size != m:
            raise ValueError(f"inconsistent shapes: H {H.shape}, A {A.shape}, n {n}, m {m}")
        self._dll = _load(library if library is not None else native_library())
        self._arrays = (H, f, A, bupper, blower, sense, rho, w)  # alive as long as the handle
        self.shift = shift
        """The QP moved to its unconstrained minimum (:class:`Shift`), or None."""
        self.iter_limit = int(iter_limit)
        self.x = np.zeros(n)
        self.lam = np.zeros(m)
        self._info = np.zeros(2)
        self._iter = ctypes.c_int(0)
        self._outputs = (
            _ptr(self.x, _DOUBLE_P),
            _ptr(self.lam, _DOUBLE_P),
            _ptr(self._info, _DOUBLE_P),
            ctypes.byref(self._iter),
        )
        self._run = self._dll.dmpc_daqp_run
        self._setup()

    def _setup(self) -> None:
        H, f, A, bu, bl, sense, rho, w = self._arrays
        flag = ctypes.c_int(0)
        handle = self._dll.dmpc_daqp_new(
            f.size,
            bu.size,
            _ptr(H, _DOUBLE_P),
            _ptr(f, _DOUBLE_P),
            _ptr(A, _DOUBLE_P),
            _ptr(bu, _DOUBLE_P),
            _ptr(bl, _DOUBLE_P),
            _ptr(sense, _INT_P),
            _ptr(rho, _DOUBLE_P),
            _ptr(w, _DOUBLE_P),
            self.iter_limit,
            self.shift.address if self.shift is not None else None,
            ctypes.byref(flag),
        )
        if not handle:
            raise RuntimeError(f"DAQP setup failed with exit flag {flag.value}")
        self._dll.dmpc_daqp_bind(handle, *self._outputs)  # where every solve writes
        self._box.value = handle

    def reset(self) -> None:
        """A fresh workspace (forget the warm start)."""
        self.close()
        self._setup()

    def solve(self, update_A: bool = False) -> tuple[int, int, float]:
        """Solve with the arrays' current data: (exit flag, iterations, solve time [s]).

        ``update_A``: ``A`` changed too (DAQP refactors its LDP form; not with a shift: exit
        flag -102).
        """
        exitflag = self._run(self._box, 1 if update_A else 0)
        return int(exitflag), self._iter.value, float(self._info[1])

    def close(self) -> None:
        """Free the workspace (also on garbage collection)."""
        if self._box.value is not None:
            self._dll.dmpc_daqp_free(self._box)
            self._box.value = None

    def __del__(self) -> None:
        self.close()


class _StepArgs(ctypes.Structure):
    """``dmpc_step`` (daqp_native.c)."""

    _fields_ = [
        ("daqp", ctypes.c_void_p),  # the address of the NativeDaqp's box of its workspace
        ("map", CCall),
        ("tail", CCall),
        ("raw", ctypes.c_void_p),
        ("P", ctypes.c_void_p),
        ("tail_raw", ctypes.c_void_p),
        ("done", ctypes.c_void_p),
        ("affine_fn", ctypes.c_void_p),  # CompiledAffine.function, or None
        ("affine", ctypes.c_void_p),  # CompiledAffine.address
    ]


class NativeStep:
    """A tick's compiled part in one C call: tick map, DAQP's update and solve, step tail.

    ``daqp`` solves the form the tick map (``tick_map``: its :class:`CCall` on its arrays)
    writes; ``raw`` is the map's input (the pose's heading at ``raw[2]``), ``P`` its full
    parameters (the state's heading-frame velocity at ``P[3:6]``), ``tail`` the step tail's
    call and ``tail_raw`` its input. :meth:`run` evaluates the map, solves and, when DAQP solved
    to a finite ``x`` (whose first three entries are the first input), evaluates the tail on
    ``u0 = x[0:3]``, ``v0 = P[3:6]``, ``theta = raw[2]`` and the rest of ``tail_raw`` as the
    caller wrote it. The same compiled code on the same arrays as the separate calls, so the
    same numbers (tests/test_daqp_native.py); one call instead of a dozen lines of Python.
    ``keep`` holds what the calls need alive. ``affine``: the form's affine map, evaluated
    after the map and before DAQP (:attr:`TickMap.affine`, compiled mode). The map must not
    vary ``A`` (DAQP is told only ``f`` and the bounds changed).
    """

    def __init__(
        self,
        daqp: NativeDaqp,
        tick_map: CCall,
        tail: CCall,
        raw: np.ndarray,
        P: np.ndarray,
        tail_raw: np.ndarray,
        keep: tuple[object, ...] = (),
        affine: CompiledAffine | None = None,
    ) -> None:
        for name, arr, size in (("raw", raw, 3), ("P", P, 6), ("tail_raw", tail_raw, 7)):
            if arr.dtype != np.float64 or not arr.flags.c_contiguous or arr.size < size:
                raise ValueError(f"{name} must be a C-contiguous float64 array of >= {size}")
        if daqp.x.size < 3:
            raise ValueError("DAQP's x must start with the first input (3 entries)")
        self.daqp = daqp
        self._done = np.zeros(1, dtype=np.intc)
        self.map_failed = False
        """The last :meth:`run`'s tick map failed."""
        self._keep = (keep, raw, P, tail_raw, affine)
        self._struct = _StepArgs(
            ctypes.addressof(daqp._box),
            tick_map,
            tail,
            raw.ctypes.data,
            P.ctypes.data,
            tail_raw.ctypes.data,
            self._done.ctypes.data,
            affine.function if affine is not None else None,
            affine.address if affine is not None else None,
        )
        self._address = ctypes.addressof(self._struct)
        self._run = daqp._dll.dmpc_step_run

    def run(self) -> tuple[int, int, bool]:
        """(DAQP's exit flag (-200: the map failed), iterations, the tail was evaluated).

        ``map_failed`` tells whether the tick map failed (then nothing was evaluated).
        """
        exitflag = self._run(self._address)
        done = int(self._done[0])
        self.map_failed = done < 0
        return exitflag, self.daqp._iter.value, done > 0


def fetch_sources(dest: Path | None = None) -> Path:
    """Download the installed daqp's source distribution (pip) and unpack its ``csrc``.

    Returns the ``csrc`` directory. Writes into a temporary directory beside ``dest`` and
    renames it into place: an interrupted fetch leaves nothing. Raises RuntimeError on failure.
    """
    target = dest if dest is not None else _default_source_dir()
    if (target / "include" / "api.h").is_file():
        return target
    version = _daqp_version()
    root = target.parent
    root.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=root.parent) as tmp:
        cmd = [
            sys.executable,
            "-m",
            "pip",
            "download",
            "--no-deps",
            "--no-binary",
            ":all:",
            f"daqp=={version}",
            "-d",
            tmp,
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        archives = sorted(Path(tmp).glob("daqp-*.tar.gz"))
        if proc.returncode != 0 or not archives:
            raise RuntimeError(f"pip could not download daqp {version}'s sources: {proc.stderr}")
        unpacked = Path(tmp) / "unpacked"
        with tarfile.open(archives[0]) as tar:
            tar.extractall(unpacked, filter="data")
        csrc = unpacked / f"daqp-{version}" / "csrc"
        if not (csrc / "include" / "api.h").is_file():
            raise RuntimeError(f"daqp {version}'s source distribution has no csrc/include/api.h")
        staged = Path(tmp) / "staged"
        staged.mkdir()
        os.replace(csrc, staged / "csrc")
        lic = unpacked / f"daqp-{version}" / "LICENSE"
        if lic.is_file():
            os.replace(lic, staged / "LICENSE")
        if root.exists():  # a partial earlier fetch: replace it
            os.replace(root, Path(tmp) / "old")
        os.replace(staged, root)
    return target
