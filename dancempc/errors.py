"""The package's exceptions and warnings: one base class, subclasses that carry the bad value."""

from __future__ import annotations

import reprlib
from typing import Any

__all__ = [
    "ConfigError",
    "DanceMpcError",
    "DanceMpcWarning",
    "DivergenceError",
    "LogFormatError",
    "OutputError",
    "ProblemsError",
    "SolverError",
]


class DanceMpcError(Exception):
    """Base class of every error raised by dancempc."""


class ProblemsError(DanceMpcError, ValueError):
    """A file or mapping with one or more invalid keys.

    Parameters
    ----------
    problems
        One ``(key_path, value, allowed)`` triple per problem: the dotted key path, the offending
        value and a sentence saying what is allowed.
    source
        Where it came from (a file path), for the message.
    """

    what = "input"
    """What was invalid, for the first line of the message."""

    def __init__(self, problems: list[tuple[str, Any, str]], source: str | None = None) -> None:
        self.problems = list(problems)
        self.source = source
        where = f" in {source}" if source else ""
        lines = [f"invalid {self.what}{where}:"]
        for key, value, allowed in self.problems:
            lines.append(f"  {key} = {_short_repr(value)}: {allowed}")
        super().__init__("\n".join(lines))

    @property
    def keys(self) -> list[str]:
        """Dotted key paths of every problem."""
        return [key for key, _, _ in self.problems]


MAX_VALUE_REPR = 200
"""Longest shown value in a :class:`ProblemsError` message [characters]."""


def _short_repr(value: Any) -> str:
    """``repr(value)``, cut to :data:`MAX_VALUE_REPR` characters (a huge value stays readable)."""
    shortener = reprlib.Repr()
    shortener.maxstring = shortener.maxother = MAX_VALUE_REPR
    shortener.maxlist = shortener.maxtuple = shortener.maxdict = 8
    text = shortener.repr(value)
    if len(text) > MAX_VALUE_REPR:
        text = text[: MAX_VALUE_REPR - 3] + "..."
    return text


class ConfigError(ProblemsError):
    """An experiment configuration is invalid (see :class:`ProblemsError`)."""

    what = "experiment configuration"


class LogFormatError(DanceMpcError, ValueError):
    """A recorded IMU log cannot be read; the message names the file and line."""

    def __init__(self, path: str, line: int | None, reason: str) -> None:
        self.path = path
        self.line = line
        self.reason = reason
        at = f", line {line}" if line is not None else ""
        super().__init__(f"{path}{at}: {reason}")


class OutputError(DanceMpcError, FileExistsError):
    """An output path dancempc refuses to write: it would overwrite, follow a link or fail.

    Raised before any work is done, so nothing is lost.
    """

    def __init__(self, path: str, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"output {path}: {reason}")


class DivergenceError(DanceMpcError, RuntimeError):
    """The simulated plant diverged (non-finite or impossible state); the run was stopped.

    Attributes ``t_s`` (music time [s]) and ``what`` (a sentence naming the value).
    """

    def __init__(self, t_s: float, what: str) -> None:
        self.t_s = float(t_s)
        self.what = what
        super().__init__(
            f"the plant diverged at t = {t_s:.3f} s: {what}; the simulation was stopped "
            "(check the forces, springs and rates of the experiment)"
        )


class SolverError(DanceMpcError, RuntimeError):
    """A QP backend is missing or failed in a way the caller must handle."""


class DanceMpcWarning(UserWarning):
    """Warnings issued by dancempc."""
