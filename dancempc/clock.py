"""Clocks: what measures a solve against ``solver.time_budget_s``.

A clock is any ``() -> float`` of seconds that only grows: ``solver.budget_clock`` picks the
solving thread's CPU time (``thread``, :func:`time.thread_time`, the default) or real time
(``wall``, :func:`time.perf_counter`).
The MPC corrector takes one (``MpcCorrector(clock=...)``), so tests decide what "late" means
instead of the machine's load: :class:`StepClock` advances by a fixed amount per reading, so a
solve "takes" exactly one step whatever the CPU is doing.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = [
    "CLOCKS",
    "Clock",
    "StepClock",
    "default_clock",
    "one_blas_thread",
    "thread_clock",
    "using_clock",
    "wall_clock",
]

Clock = Callable[[], float]
"""A monotonic clock [s]."""

wall_clock: Clock = time.perf_counter
"""The real clock (monotonic, high resolution)."""

thread_clock: Clock = time.thread_time
"""The calling thread's CPU time: what a solve costs, not the time other processes ran."""

CLOCKS: dict[str, Clock] = {"wall": wall_clock, "thread": thread_clock}
"""The clocks ``solver.budget_clock`` names."""


class StepClock:
    """A fake clock that advances by ``step_s`` each time it is read.

    Two readings around a solve are ``step_s`` apart, so every solve takes ``step_s`` [s]:
    ``StepClock(0.0)`` makes every solve instant, ``StepClock(budget + 1e-3)`` every solve late.
    """

    def __init__(self, step_s: float = 0.0, start_s: float = 0.0) -> None:
        if not (step_s >= 0.0 and math.isfinite(step_s)):
            raise ValueError(f"step_s must be a finite time >= 0 [s], got {step_s!r}")
        self.step_s = float(step_s)
        self._now = float(start_s)
        self.readings = 0

    def __call__(self) -> float:
        """The current time [s]; then advance by ``step_s``."""
        now = self._now
        self._now += self.step_s
        self.readings += 1
        return now


_factory: Callable[[], Clock] | None = None


def default_clock(kind: str) -> Clock:
    """The clock a corrector uses when it is given none: ``CLOCKS[kind]`` (``solver.budget_clock``).

    Inside :func:`using_clock`, the block's clock whatever ``kind`` says (the test suite's seam).
    Raises ValueError for an unknown ``kind``.
    """
    if kind not in CLOCKS:
        raise ValueError(f"unknown clock {kind!r}; allowed: {', '.join(CLOCKS)}")
    return CLOCKS[kind] if _factory is None else _factory()


@contextmanager
def using_clock(factory: Callable[[], Clock]) -> Iterator[None]:
    """Within the block, :func:`default_clock` returns ``factory()`` (one clock per corrector).

    The seam for the test suite (``tests/conftest.py``: every solve takes 0 s on a
    :class:`StepClock`, so no test depends on the machine's speed or load) and for scripts whose
    numbers must not depend on it (``benchmarks/frames_table.py``).
    """
    global _factory
    previous = _factory
    _factory = factory
    try:
        yield
    finally:
        _factory = previous


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """BLAS (OpenBLAS, MKL...) on the calling thread only, inside the block (threadpoolctl).

    For a control loop: its products are small (the QP's matrices, tens to hundreds of rows),
    and a multi-threaded BLAS hands part of each to helper threads, which then spin waiting for
    the next. The thread clock (``solver.budget_clock: thread``) does not count the helpers'
    share but does count the caller's spinning while they are descheduled: on a loaded 2-core
    machine one certified OSQP polish measured 1.25 s of thread CPU (3.6 s wall) instead of
    ~1 ms. On one thread a solve's time is its own work, whatever else runs, and the results do
    not depend on the machine's core count: a multi-threaded OpenBLAS splits some products'
    sums among its threads (eight golden runs changed in their last bits, 1e-12 relative, when
    the simulation moved to one thread).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
