"""Pacing the control loop: sleep until the next tick's slot, and say when the current one ends.

- :class:`GridPacer` (the default of ``serve``): slots on a fixed grid ``t0 + k T``, so the
  ticks stay locked to the wall clock and the music (a tick that ends late is followed at once
  by the next, which catches up). A tick that ends more than one period late restarts the grid
  from now; the time lost is added to :attr:`GridPacer.slip_s`.
- :class:`RateLimiterPacer`: ``loop_rate_limiters.RateLimiter`` (S. Caron), which schedules each
  tick one period after the previous wake-up, so every wake-up's latency delays all later ticks
  (the loop drifts behind the music by the accumulated latency; ``benchmarks/serve_loop.py``
  measures both).
- :class:`FreeRunPacer`: no sleeping at all (replays as fast as possible); the slot of a tick is
  one period from its start.

All take the wall clock (and sleep) as arguments, so tests run them on a fake clock.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Protocol

__all__ = ["FreeRunPacer", "GridPacer", "Pacer", "RateLimiterPacer", "make_pacer"]


class Pacer(Protocol):
    """Schedules the loop's ticks."""

    period_s: float

    def start(self) -> None:
        """The first tick's slot starts now."""

    def deadline(self) -> float:
        """Clock time at which the current tick's slot ends."""

    def wait(self) -> None:
        """Sleep until the next tick's slot starts."""


class GridPacer:
    """Slots on a fixed grid ``t0 + k period``; see the module docstring.

    Parameters
    ----------
    period_s
        Wall-clock period [s].
    clock, sleep
        Monotonic clock [s] and sleep function (defaults: ``time.perf_counter``, ``time.sleep``).
    """

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period_s must be positive and finite, got {period_s!r}")
        self.period_s = float(period_s)
        self._clock = clock
        self._sleep = sleep
        self._t0 = clock()
        self._k = 0
        self.slip_s = 0.0
        """Time the grid was restarted by (ticks that ended more than a period late) [s]."""

    def start(self) -> None:
        """The first slot starts now."""
        self._t0 = self._clock()
        self._k = 0
        self.slip_s = 0.0

    def deadline(self) -> float:
        """End of the current slot."""
        return self._t0 + (self._k + 1) * self.period_s

    def wait(self) -> None:
        """Sleep until the next slot (at once if it has begun)."""
        self._k += 1
        target = self._t0 + self._k * self.period_s
        now = self._clock()
        if now > target + self.period_s:
            self.slip_s += now - target
            self._t0, self._k = now, 0
            return
        if now < target:
            self._sleep(target - now)


class RateLimiterPacer:
    """``loop_rate_limiters.RateLimiter`` as a pacer (real clock only).

    Parameters
    ----------
    period_s
        Wall-clock period [s].
    """

    def __init__(self, period_s: float) -> None:
        from loop_rate_limiters import RateLimiter

        self._factory = RateLimiter
        self.period_s = float(period_s)
        self._limiter = RateLimiter(1.0 / self.period_s, warn=False)

    def start(self) -> None:
        """A fresh limiter: the first slot starts now."""
        self._limiter = self._factory(1.0 / self.period_s, warn=False)

    def deadline(self) -> float:
        """The limiter's next tick."""
        return float(self._limiter.next_tick)

    def wait(self) -> None:
        """The limiter's sleep."""
        self._limiter.sleep()


class FreeRunPacer:
    """No sleeping; a tick's slot is one period from the moment its deadline is asked."""

    def __init__(self, period_s: float, clock: Callable[[], float] = time.perf_counter) -> None:
        self.period_s = float(period_s)
        self._clock = clock

    def start(self) -> None:
        """Nothing to schedule."""

    def deadline(self) -> float:
        """One period from now."""
        return self._clock() + self.period_s

    def wait(self) -> None:
        """Return at once."""


PACERS = ("grid", "rate-limiter")
"""Names of the real-time pacers (``serve --pacer``)."""


def make_pacer(kind: str, dt_s: float, speed: float) -> Pacer:
    """The pacer for music period ``dt_s`` [s] played ``speed`` times faster (inf: free-running)."""
    if not speed > 0.0:
        raise ValueError(f"speed must be > 0 (inf: as fast as possible), got {speed!r}")
    period = dt_s / speed
    if math.isinf(speed):
        return FreeRunPacer(dt_s)
    if kind == "grid":
        return GridPacer(period)
    if kind == "rate-limiter":
        return RateLimiterPacer(period)
    raise ValueError(f"pacer must be one of {PACERS}, got {kind!r}")
