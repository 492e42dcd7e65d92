"""QP backends of the MPC corrector, one file per solver (named so none shadows its package).

The registry (:mod:`dancempc.correctors.registry`) lists them; :func:`make_backend` builds one by
name (importing its module only then).

Every backend is built once from an :class:`~dancempc.correctors.qp.MpcQp` and answers
``solve(p) -> QpSolution`` for a parameter vector ``p``: it updates only what changed (vectors,
and the nonzeros of ``A`` when they depend on ``p``), warm starts, solves and reports a
normalised status.
"""

from __future__ import annotations

import importlib

from dancempc.config import SolverConfig
from dancempc.correctors.backends.base import QpBackend, QpSolution
from dancempc.correctors.qp import MpcQp
from dancempc.correctors.registry import backend_spec
from dancempc.errors import SolverError

__all__ = ["QpBackend", "QpSolution", "make_backend"]


def make_backend(qp: MpcQp, solver: SolverConfig) -> QpBackend:
    """Build the backend named by ``solver.backend``.

    Raises
    ------
    SolverError
        If the backend's package or CasADi plugin is not available.
    """
    spec = backend_spec(solver.backend)
    module_name, _, class_name = spec.target.partition(":")
    try:
        backend_class = getattr(importlib.import_module(module_name), class_name)
        backend: QpBackend = backend_class(qp, solver)
    except ImportError as error:
        raise SolverError(
            f"QP backend {spec.name!r} needs a package that is not installed ({error}); "
            "install it or choose another solver.backend"
        ) from error
    backend.name = spec.name
    return backend
