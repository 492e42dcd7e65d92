"""QP backends of the MPC corrector, one file per solver (named so none shadows its package).

Every backend is built once from an :class:`~dancempc.correctors.qp.MpcQp` and answers
``solve(p) -> QpSolution`` for a parameter vector ``p``: it updates only what changed (vectors,
and the nonzeros of ``A`` when they depend on ``p``), warm starts, solves and reports a
normalised status.
"""

from __future__ import annotations

from dancempc.correctors.backends.base import QpBackend, QpSolution, make_backend

__all__ = ["QpBackend", "QpSolution", "make_backend"]
