"""The backend protocol and the solution dataclass.

The backends are listed, and built by name, in :mod:`dancempc.correctors.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dancempc.correctors.status import SolverStatus

__all__ = ["BIG", "QpBackend", "QpSolution"]

BIG = 1e30
"""Stand-in for an infinite bound where a solver wants a finite number."""


@dataclass(slots=True)  # one a tick (issue 13)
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
        The backend's status mapped onto :class:`~dancempc.correctors.status.SolverStatus`.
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
    status: SolverStatus
    iterations: int
    solve_time_s: float
    raw_status: str = ""
    extras: dict[str, float] = field(default_factory=dict)


class QpBackend(Protocol):
    """A QP solver set up once for one :class:`~dancempc.correctors.qp.MpcQp`.

    Built as ``Backend(qp, solver_config)``; ``name`` is its registry name.
    """

    name: str

    def solve(self, p: np.ndarray) -> QpSolution:
        """Update the problem to parameters ``p``, warm start, solve."""

    def reset(self) -> None:
        """Forget the warm start."""
