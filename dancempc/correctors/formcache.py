"""A disk cache of the MPC's QP forms: the symbolic build once per configuration, not per process.

Building a form (:class:`~dancempc.correctors.qp._QpForm`) writes the QP with CasADi symbols and
turns it into numbers: about 0.1 s per form at N = 25 and a second at N = 100, in every process
that builds an MPC (each mode of ``compare``, each tuning trial's worker, each test). The result
is only arrays, a sparsity pattern and at most one CasADi function, so it is stored as a NumPy
``.npz`` file (``allow_pickle=False``: loading runs no code of the file) and loaded in a few
milliseconds.

Key: a SHA-256 of everything the build reads — the form's name, the MPC configuration, the drive
(its class and configuration), the period, the heading mode, the torso model and the terminal
cost — together with the sources of the modules that do the build (``qp.py``, ``drive.py``, this
module) and the versions of CasADi, NumPy and SciPy. A change to any of them is a new key; an old
entry is never read again (delete the directory to reclaim the space).

Where: ``<jit directory>/qp`` (:func:`~dancempc.jit.jit_directory`, i.e.
``$DANCEMPC_JIT_DIR``, else ``$XDG_CACHE_HOME/dancempc/jit``, else ``~/.cache/dancempc/jit``).
``DANCEMPC_QP_CACHE=0`` turns the cache off. A cache that cannot be written (read-only home,
a file in the way) or an entry that cannot be read (truncated, another format) is logged and the
form is built as without a cache: the cache only ever saves time.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
import scipy
import scipy.sparse as sp

if TYPE_CHECKING:
    from dancempc.correctors.qp import _QpForm

__all__ = ["CACHE_ENV", "cache_directory", "cached_form", "form_from_arrays", "form_to_arrays"]

logger = logging.getLogger(__name__)

CACHE_ENV = "DANCEMPC_QP_CACHE"
"""Environment variable: ``0`` turns the form cache off."""

_FORMAT = "dancempc-qp-form-1"
_RUNTIME = ("_buf", "_eval")
"""Attributes rebuilt on load (a CasADi buffer bound to the form's own arrays)."""
_VIEW_BASE = "_aff_out"
"""The array that some outputs (q, l, u, A_nz) are views of: they stay views after a load."""


def cache_directory() -> Path:
    """Where the forms are kept (see the module docstring)."""
    from dancempc.jit import jit_directory

    return jit_directory() / "qp"


def enabled() -> bool:
    """False if ``$DANCEMPC_QP_CACHE`` is ``0`` (or ``false``, ``no``, ``off``)."""
    return os.environ.get(CACHE_ENV, "1").strip().lower() not in ("0", "false", "no", "off")


_SOURCES_DIGEST: str | None = None


def _sources_digest() -> str:
    """SHA-256 of the build's own sources and of the libraries' versions (once per process)."""
    global _SOURCES_DIGEST
    if _SOURCES_DIGEST is None:
        from dancempc.correctors import qp
        from dancempc.robot import drive

        h = hashlib.sha256()
        for module in (qp, drive):
            h.update(Path(str(module.__file__)).read_bytes())
        h.update(Path(__file__).read_bytes())
        versions = (ca.CasadiMeta.version(), np.__version__, scipy.__version__)
        h.update("casadi {} numpy {} scipy {}".format(*versions).encode())
        _SOURCES_DIGEST = h.hexdigest()
    return _SOURCES_DIGEST


def cache_key(parts: Iterable[str | bytes]) -> str:
    """The entry's name for the build inputs ``parts`` (with the sources' digest)."""
    h = hashlib.sha256(_FORMAT.encode())
    h.update(_sources_digest().encode())
    for part in parts:
        data = part.encode() if isinstance(part, str) else bytes(part)
        h.update(len(data).to_bytes(8, "little"))  # length-prefixed: no two splits collide
        h.update(data)
    return h.hexdigest()[:32]


# ------------------------------------------------------------------------------ (de)serialise
def form_to_arrays(form: _QpForm) -> dict[str, np.ndarray]:
    """Every attribute of ``form`` as named arrays (no pickles).

    Raises TypeError on a type it cannot store, so that a new attribute is never left out.
    """
    out: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {}
    base: np.ndarray = getattr(form, _VIEW_BASE)
    base_address = int(base.__array_interface__["data"][0])
    for name, value in vars(form).items():
        if name in _RUNTIME:
            continue
        if isinstance(value, np.ndarray):
            if value is not base and value.base is base:
                start = int(value.__array_interface__["data"][0]) - base_address
                meta[name] = {"view": [start // base.itemsize, int(value.size)]}
            else:
                out[f"a.{name}"] = value
        elif sp.issparse(value):
            m = value.tocsc() if value.format == "csc" else value.tocsr()
            out[f"s.{name}.data"] = m.data
            out[f"s.{name}.indices"] = m.indices
            out[f"s.{name}.indptr"] = m.indptr
            meta[name] = {"sparse": m.format, "shape": list(m.shape)}
        elif isinstance(value, ca.Sparsity):
            out[f"p.{name}.colind"] = np.asarray(value.colind(), dtype=np.int64)
            out[f"p.{name}.row"] = np.asarray(value.row(), dtype=np.int64)
            meta[name] = {"sparsity": [int(value.size1()), int(value.size2())]}
        elif isinstance(value, ca.Function):
            out[f"f.{name}"] = np.array(value.serialize())
            meta[name] = {"function": True}
        elif value is None or isinstance(value, bool | int | float | str):
            meta[name] = {"value": value}
        elif isinstance(value, list) and all(isinstance(v, str | tuple) for v in value):
            meta[name] = {"list": [list(v) if isinstance(v, tuple) else v for v in value]}
            meta[name]["tuples"] = bool(value) and isinstance(value[0], tuple)
        else:
            raise TypeError(f"form attribute {name!r} of type {type(value).__name__} not storable")
    out["meta"] = np.array(json.dumps(meta))
    return out


def form_from_arrays(data: dict[str, np.ndarray] | Any) -> _QpForm:
    """The form :func:`form_to_arrays` stored, with its views and CasADi buffer rebuilt."""
    from dancempc.correctors.qp import _QpForm

    form = _QpForm()
    meta: dict[str, Any] = json.loads(str(data["meta"]))
    for key in data:  # an NpzFile is a mapping too
        if key.startswith("a."):
            setattr(form, key[2:], np.array(data[key]))
    for name, entry in meta.items():
        if "view" in entry:
            start, size = entry["view"]
            setattr(form, name, getattr(form, _VIEW_BASE)[start : start + size])
        elif "sparse" in entry:
            cls = sp.csc_matrix if entry["sparse"] == "csc" else sp.csr_matrix
            parts = (data[f"s.{name}.data"], data[f"s.{name}.indices"], data[f"s.{name}.indptr"])
            setattr(form, name, cls(tuple(np.array(p) for p in parts), shape=entry["shape"]))
        elif "sparsity" in entry:
            n_rows, n_cols = entry["sparsity"]
            colind = np.asarray(data[f"p.{name}.colind"]).tolist()
            row = np.asarray(data[f"p.{name}.row"]).tolist()
            setattr(form, name, ca.Sparsity(n_rows, n_cols, colind, row))
        elif "function" in entry:
            setattr(form, name, ca.Function.deserialize(str(data[f"f.{name}"])))
        elif "value" in entry:
            setattr(form, name, entry["value"])
        elif "list" in entry:
            values = entry["list"]
            setattr(form, name, [tuple(v) for v in values] if entry["tuples"] else values)
    form._bind()
    return form


# ------------------------------------------------------------------------------------- cache
def cached_form(parts: Iterable[str | bytes], build: Callable[[], _QpForm]) -> _QpForm:
    """The form for the build inputs ``parts``: from the cache, else ``build()`` (then stored)."""
    if not enabled():
        return build()
    directory = cache_directory()
    path = directory / f"{cache_key(parts)}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as data:
                return form_from_arrays(data)
        except Exception as error:  # noqa: BLE001 - any unreadable entry: build it again
            logger.warning("QP form cache entry %s unreadable (%s): building it", path, error)
    form = build()
    try:
        _store(path, form_to_arrays(form))
    except OSError as error:
        logger.info("QP form cache %s not writable (%s): form not stored", directory, error)
    return form


def _store(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` whole or not at all (a temp file renamed over it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=".npz.tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)  # atomic; a concurrent writer stores the same bytes
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
