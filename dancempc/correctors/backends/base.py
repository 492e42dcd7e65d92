"""The backend protocol, the solution dataclass and the factory."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dancempc.config import SolverConfig
from dancempc.correctors.qp import MpcQp
from dancempc.errors import SolverError

__all__ = ["QpBackend", "QpSolution", "make_backend", "STATUSES", "BIG"]

STATUSES = (
    "solved",
    "solved_inaccurate",
    "max_iter",
    "time_limit",
    "infeasible",
    "error",
)
"""Normalised statuses every backend maps its own onto."""

BIG = 1e30
"""Stand-in for an infinite bound where a solver wants a finite number."""


@dataclass
class QpSolution:
    """The outcome of one QP solve.

    Attributes
    ----------
    found
        Whether the status is ``solved`` or ``solved_inaccurate`` and ``z`` is finite.
    z
        Primal solution in the backend's form (NaN when nothing usable came back).
    inputs
        (N, 3) input sequence, heading frame [m/s^2, rad/s^2].
    status
        One of :data:`STATUSES` (or ``forced:<...>`` from a fault injector).
    iterations
        Solver iterations.
    solve_time_s
        Wall time of update + solve as the corrector runs it [s].
    raw_status
        The solver's own status text.
    extras
        Anything else a backend reports (e.g. OSQP's polish status).
    """

    found: bool
    z: np.ndarray
    inputs: np.ndarray
    status: str
    iterations: int
    solve_time_s: float
    raw_status: str = ""
    extras: dict[str, float] = field(default_factory=dict)


class QpBackend(Protocol):
    """A QP solver set up once for one :class:`MpcQp`."""

    name: str

    def solve(self, p: np.ndarray) -> QpSolution:
        """Update the problem to parameters ``p``, warm start, solve."""

    def reset(self) -> None:
        """Forget the warm start."""


def make_backend(qp: MpcQp, solver: SolverConfig) -> QpBackend:
    """Build the backend named by ``solver.backend``.

    Raises
    ------
    SolverError
        If the backend's package or CasADi plugin is not available.
    """
    name = solver.backend
    try:
        if name == "osqp":
            from dancempc.correctors.backends.osqp_ import OsqpBackend

            return OsqpBackend(qp, solver)
        if name == "daqp":
            from dancempc.correctors.backends.daqp_ import DaqpBackend

            return DaqpBackend(qp, solver)
        from dancempc.correctors.backends.casadi_ import CasadiConicBackend

        return CasadiConicBackend(qp, solver)
    except ImportError as error:
        raise SolverError(
            f"QP backend {name!r} needs a package that is not installed ({error}); "
            "install it or choose another solver.backend"
        ) from error
