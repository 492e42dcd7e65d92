"""One vocabulary for a corrector's solver status: backends, the MPC's fallback, safety and logs.

Every QP backend maps its solver's own codes onto :class:`SolverStatus`; the MPC's fallback
logic uses a solve only when its status is :attr:`~SolverStatus.usable`; the safety supervisor
takes a tick's command as fresh only when the status is :attr:`~SolverStatus.ok`; the log's
``solver_status`` column holds the member's value (``"solved"``, ...).
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["SolverStatus"]


class SolverStatus(StrEnum):
    """The outcome of a corrector's decision (its value is what the log holds)."""

    NONE = "none"
    """No solver: the paper corrector's closed-form decision (a success)."""
    SOLVED = "solved"
    """Solved to the requested accuracy."""
    SOLVED_INACCURATE = "solved_inaccurate"
    """Solved, but only to a lower accuracy (the MPC checks the result before using it)."""
    MAX_ITER = "max_iter"
    """Iteration limit reached."""
    TIME_LIMIT = "time_limit"
    """The solver's own time limit reached."""
    INFEASIBLE = "infeasible"
    """Primal or dual infeasible (as the backends report it)."""
    PRIMAL_INFEASIBLE = "primal_infeasible"
    """Primal infeasible (injected faults name which)."""
    DUAL_INFEASIBLE = "dual_infeasible"
    """Dual infeasible (injected faults name which)."""
    ERROR = "error"
    """The solver failed or raised; also any status text not in this vocabulary."""
    INVALID_INPUT = "invalid_input"
    """The corrector's input (pose, velocity) was not finite: nothing was solved."""
    FORCED_FAILURE = "forced_failure"
    """A test's injected failure."""

    @property
    def usable(self) -> bool:
        """A solve whose result the MPC may use (``solved`` or ``solved_inaccurate``)."""
        return self in _USABLE

    @property
    def ok(self) -> bool:
        """A fresh, successful decision (``none``, ``solved`` or ``solved_inaccurate``)."""
        return self in _OK

    @classmethod
    def parse(cls, value: object) -> SolverStatus:
        """The member named by ``value``; :attr:`ERROR` for anything else.

        Case, surrounding blanks and spaces for underscores are forgiven.
        """
        if isinstance(value, SolverStatus):
            return value
        try:
            return cls(str(value).strip().lower().replace(" ", "_"))
        except ValueError:
            return cls.ERROR


_USABLE = frozenset({SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE})
_OK = frozenset({SolverStatus.NONE, SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE})
