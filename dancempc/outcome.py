"""How a run ended: normally, stopped by the safety supervisor, degraded, or with fallbacks.

The one judgement the final table, ``metrics.json`` (under ``"outcome"``), the CLI summary and the
figures all show, so a run that the supervisor stopped at 0.72 s cannot look like a good one.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

__all__ = ["DEGRADING_REASONS", "Outcome", "judge"]

DEGRADING_REASONS = ("estimator_fault", "stale_command", "nonfinite_command")
"""Safety reasons that mean the run was degraded (not the planned limits of normal operation)."""

Status = Literal["ok", "fallbacks", "degraded", "stopped", "stopped_resumed"]


@dataclass(frozen=True)
class Outcome:
    """The judgement of one run.

    Attributes
    ----------
    status
        ``stopped``: ended in the supervisor's stop mode; ``stopped_resumed``: stopped at least once
        but ended moving; ``degraded``: a degrading reason (:data:`DEGRADING_REASONS`) was active;
        ``fallbacks``: the corrector used its fallback command; ``ok``: none of these. The worst
        applies.
    summary
        One line for people, e.g. ``STOPPED at 0.72 s (force_quasi_static), did not resume``.
    stop_time_s
        Music time of the first stop tick [s], or None.
    stop_reasons
        Stop reasons seen (in :data:`~dancempc.safety.STOP_REASONS` order).
    stopped_s, degraded_s
        Time spent stopped / with a degrading reason [s].
    fallback_ticks
        Ticks on the corrector's fallback command.
    first_fallback_s
        Music time of the first fallback tick [s], or None.
    """

    status: Status
    summary: str
    stop_time_s: float | None = None
    stop_reasons: tuple[str, ...] = ()
    stopped_s: float = 0.0
    degraded_s: float = 0.0
    degraded_reasons: tuple[str, ...] = ()
    fallback_ticks: int = 0
    first_fallback_s: float | None = None
    spans: dict[str, list[tuple[float, float]]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True if nothing went wrong."""
        return self.status == "ok"

    @property
    def short(self) -> str:
        """Table cell: ``ok``, ``STOPPED 0.72 s``, ``stopped+resumed``, ``degraded``... ."""
        if self.status == "stopped":
            return f"STOPPED {self.stop_time_s:.2f} s"
        if self.status == "stopped_resumed":
            return "stopped+resumed"
        if self.status == "fallbacks":
            return f"{self.fallback_ticks} fallbacks"
        return self.status

    def as_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (for ``metrics.json``)."""
        record = asdict(self)
        record["short"] = self.short
        record["stop_reasons"] = list(self.stop_reasons)
        record["degraded_reasons"] = list(self.degraded_reasons)
        record["spans"] = {k: [list(s) for s in v] for k, v in self.spans.items()}
        return record


def _spans(t: np.ndarray, mask: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """Contiguous ``[start, end)`` time spans where ``mask`` holds."""
    if not mask.any():
        return []
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return [(float(t[a]), float(t[b - 1] + dt)) for a, b in zip(starts, ends, strict=True)]


def judge(data: dict[str, np.ndarray], dt_s: float) -> Outcome:
    """Judge a run from its time series (``t_s``, ``safety_state``, ``fallback`` columns)."""
    # Imported here: a figure process unpickles outcomes with matplotlib only (no configs).
    from dancempc.safety import STOP_REASONS, parse_state

    t = np.asarray(data["t_s"], dtype=float)
    if t.size == 0:
        return Outcome("ok", "no ticks")
    parsed = [parse_state(s) for s in data["safety_state"]]
    modes = np.array([m for m, _ in parsed])
    stop = modes == "stop"
    reduced = modes == "reduced"
    degrading = np.array([any(r in DEGRADING_REASONS for r in rs) for _, rs in parsed])
    fallback = np.array([bool(f) and str(f) not in ("nan", "none") for f in data["fallback"]])
    seen = {r for _, rs in parsed for r in rs}
    stop_reasons = tuple(r for r in STOP_REASONS if r in seen)
    degraded_reasons = tuple(r for r in DEGRADING_REASONS if r in seen)
    spans = {
        "stop": _spans(t, stop, dt_s),
        "reduced": _spans(t, reduced, dt_s),
        "degraded": _spans(t, degrading, dt_s),
        "fallback": _spans(t, fallback, dt_s),
    }
    stop_time = float(t[np.argmax(stop)]) if stop.any() else None
    n_fallback = int(fallback.sum())
    first_fallback = float(t[np.argmax(fallback)]) if n_fallback else None
    why = f" ({', '.join(stop_reasons)})" if stop_reasons else ""
    parts = []
    status: Status = "ok"
    if stop.any():
        if stop[-1]:
            status = "stopped"
            parts.append(f"STOPPED at {stop_time:.2f} s{why}, did not resume")
        else:
            status = "stopped_resumed"
            episodes = len(spans["stop"])
            parts.append(f"stopped {episodes}x{why}, first at {stop_time:.2f} s, resumed")
    if degrading.any():
        status = status if status != "ok" else "degraded"
        parts.append(f"degraded {degrading.sum() * dt_s:.2f} s ({', '.join(degraded_reasons)})")
    if n_fallback:
        status = status if status != "ok" else "fallbacks"
        parts.append(f"{n_fallback} fallback ticks (first at {first_fallback:.2f} s)")
    return Outcome(
        status=status,
        summary="; ".join(parts) if parts else "ok",
        stop_time_s=stop_time,
        stop_reasons=stop_reasons,
        stopped_s=float(stop.sum() * dt_s),
        degraded_s=float(degrading.sum() * dt_s),
        degraded_reasons=degraded_reasons,
        fallback_ticks=n_fallback,
        first_fallback_s=first_fallback,
        spans=spans,
    )
