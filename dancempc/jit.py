"""The C compiler and the cache of what it builds: run-time compiled code's one place (issue 13).

The tick map (:mod:`dancempc.correctors.tickmap`), the reference window, DAQP's native shim and
the sample path (:mod:`dancempc.sample_path`) are C built once by the system compiler (``cc``,
or ``$CC``) into a shared library kept in a cache keyed by a hash of what the build reads
(``$DANCEMPC_JIT_DIR``, else ``$XDG_CACHE_HOME/dancempc/jit``, else ``~/.cache/dancempc/jit``).
This module needs neither CasADi nor NumPy: a paper-mode controller builds its sample path
without importing them.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

__all__ = ["build_library", "built", "compile_source", "jit_directory", "load_checked"]

logger = logging.getLogger(__name__)


def jit_directory() -> Path:
    """Where run-time compiled libraries are cached (see the module docstring)."""
    env = os.environ.get("DANCEMPC_JIT_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dancempc" / "jit"


def _compiler() -> str | None:
    cc = os.environ.get("CC") or "cc"
    return shutil.which(cc)


def compile_source(
    name: str, source: str, flags: tuple[str, ...], directory: Path | None = None
) -> Path:
    """The path of a C ``source``'s shared library, built once into ``directory``.

    Cached by a hash of the source, the compiler and ``flags``. Raises RuntimeError if no C
    compiler is found, the compiler fails or the cache cannot be written.
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError(f"no C compiler: set $CC or install cc (building {name})")
    digest = hashlib.sha256((source + cc + " ".join(flags)).encode()).hexdigest()[:20]

    def arguments(tmp: Path) -> list[str]:
        src = tmp / f"{name}.c"
        src.write_text(source)
        return [*flags, "-fPIC", "-shared", str(src), "-lm"]

    return build_library(f"{name}_{digest}", arguments, name, directory)


def build_library(
    stem: str,
    arguments: Callable[[Path], list[str]],
    what: str,
    directory: Path | None = None,
) -> Path:
    """``<directory>/<stem>.so``, built once by the C compiler; the caller's ``stem`` holds a hash.

    The hash must cover everything the build reads. ``arguments(tmp)`` gives the compiler's
    arguments (sources, flags, libraries; not ``-o``) and may write sources into ``tmp``.

    The library is compiled in a temporary directory beside it and renamed into place, so a
    concurrent or interrupted build never leaves a half-written one. Raises RuntimeError
    (naming ``what``) if there is no compiler, the compiler fails or the cache is not writable.
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError(f"no C compiler: set $CC or install cc (building {what})")
    directory = jit_directory() if directory is None else directory
    lib = directory / f"{stem}.so"
    if lib.exists():
        return lib
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=directory) as tmp:
            out = Path(tmp) / lib.name
            cmd = [cc, *arguments(Path(tmp)), "-o", str(out)]
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                raise RuntimeError(f"compiling {what} failed: {proc.stderr.strip()[:2000]}")
            os.replace(out, lib)  # atomic: a concurrent build of the same inputs is identical
    except OSError as error:  # e.g. a read-only cache: the caller may fall back
        raise RuntimeError(f"cannot build {what} in {directory}: {error}") from error
    logger.info("compiled %s into %s", what, lib)
    return lib


def built(mode: str, build: Callable[[], T], what: str) -> T | None:
    """``build()`` as ``control.compiled`` says (None: the Python code).

    ``python``: None; ``compiled``: its result (its RuntimeError without a compiler); ``auto``:
    its result, or None if it raises RuntimeError (logged).
    """
    if mode not in ("auto", "compiled", "python"):
        raise ValueError(f"compiled must be 'auto', 'compiled' or 'python', got {mode!r}")
    if mode == "python":
        return None
    if mode == "compiled":
        return build()
    try:
        return build()
    except RuntimeError as error:
        logger.info("%s not compiled (%s): the Python code", what, error)
        return None


_LOADED: dict[Path, ctypes.CDLL] = {}


def load_checked(
    name: str,
    source: str | Path,
    flags: tuple[str, ...],
    layout: str | None = None,
    expected: tuple[int, ...] = (),
) -> ctypes.CDLL:
    """The library of the C ``source`` (text or file), compiled once (cached), loaded once.

    With ``layout``, ``layout(i)`` (a C function ``int layout(int)``) must return
    ``expected[i]`` for every ``i``: the sizes the C file and its Python module share.
    RuntimeError if there is no compiler, the build fails, or the two disagree (which only an
    edit of one file without the other can do).
    """
    text = source.read_text() if isinstance(source, Path) else source
    lib = compile_source(name, text, flags)
    if lib not in _LOADED:
        dll = ctypes.CDLL(str(lib))
        if layout is not None:
            function = getattr(dll, layout)
            function.restype = ctypes.c_int
            function.argtypes = [ctypes.c_int]
            sizes = tuple(function(i) for i in range(len(expected)))
            if sizes != expected:
                raise RuntimeError(f"{name}'s layout {sizes} is not its module's {expected}")
        _LOADED[lib] = dll
    return _LOADED[lib]
