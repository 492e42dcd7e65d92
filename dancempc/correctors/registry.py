"""The QP backends of the MPC corrector: one table, the only place their names are written.

``solver.backend`` in the config accepts :data:`BACKEND_NAMES`;
:func:`dancempc.correctors.backends.make_backend` builds one by importing the module the table
names only then (so a missing optional solver fails only when chosen). This module imports
nothing, so :mod:`dancempc.config` can take the names from it without an import circle.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BACKENDS", "BACKEND_NAMES", "BackendSpec", "backend_spec"]


@dataclass(frozen=True)
class BackendSpec:
    """One QP backend.

    Attributes
    ----------
    name
        The value of ``solver.backend``.
    target
        ``module:Class`` of its implementation (``Class(qp, solver_config)``).
    constant_matrices
        Whether it keeps the QP matrices fixed (no refactorisation per tick): ``auto`` heading
        linearisation is then ``frozen`` (else ``plan``).
    description
        One line for the config reference.
    """

    name: str
    target: str
    constant_matrices: bool
    description: str


BACKENDS: tuple[BackendSpec, ...] = (
    BackendSpec(
        "daqp",
        "dancempc.correctors.backends.daqp_:DaqpBackend",
        True,
        "DAQP dense active-set",
    ),
    BackendSpec(
        "osqp",
        "dancempc.correctors.backends.osqp_:OsqpBackend",
        True,
        "OSQP directly, velocity form, certified polish",
    ),
    BackendSpec(
        "casadi-osqp",
        "dancempc.correctors.backends.casadi_:CasadiConicBackend",
        False,
        "OSQP through CasADi's conic interface",
    ),
    BackendSpec(
        "casadi-qpoases",
        "dancempc.correctors.backends.casadi_:CasadiConicBackend",
        False,
        "qpOASES through CasADi",
    ),
    BackendSpec(
        "casadi-hpipm",
        "dancempc.correctors.backends.casadi_:CasadiConicBackend",
        False,
        "HPIPM through CasADi",
    ),
)
"""Every backend, the default (``daqp``, docs/mpc.md: Backends) first."""

BACKEND_NAMES: tuple[str, ...] = tuple(b.name for b in BACKENDS)
"""The names ``solver.backend`` accepts."""


def backend_spec(name: str) -> BackendSpec:
    """The :class:`BackendSpec` named ``name``; ``KeyError`` naming the known ones otherwise."""
    for spec in BACKENDS:
        if spec.name == name:
            return spec
    raise KeyError(f"unknown QP backend {name!r}; known: {list(BACKEND_NAMES)}")
