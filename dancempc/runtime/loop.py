"""The real-time loop of ``dancempc serve``: read the IMU, tick the controller, send, pace.

One control tick ``k`` (music time ``t_k = k dt``):

1. read every packet that arrived since the last tick (non-blocking) and give each IMU sample to
   :meth:`Controller.observe <dancempc.controller.Controller.observe>`, in time order;
2. :meth:`Controller.tick <dancempc.controller.Controller.tick>` with the latest odometry (or,
   when the source has none, the base dead-reckoned from the previous commands);
3. send the command to the drive;
4. sleep until the next tick (:mod:`dancempc.runtime.pacing`).

Before ``t = 0`` the loop reads the IMU (waiting at most one period per read) and calibrates, the
robot still; no command is sent then. After the last tick (or on Ctrl-C) it sends one ``stop``
command with zero velocity.

The loop measures, per tick, the *tick time* (wall time from the tick's start to its command sent)
and whether it missed its *deadline* (command sent after the tick's slot on the schedule ended).
A tick that reads no IMU sample counts towards the supervisor's IMU timeout (``safety.
sample_timeout_s`` and ``safety.imu_timeout_s``): the controller brakes, the loop keeps running.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from dancempc.errors import DanceMpcError
from dancempc.runtime.pacing import FreeRunPacer, Pacer
from dancempc.types import BaseState, ImuSample

__all__ = ["CalibrationError", "LoopResult", "ServedController", "run_loop"]

log = logging.getLogger(__name__)


class CalibrationError(DanceMpcError):
    """The IMU delivered too few samples to calibrate in the time allowed."""


class ServedController(Protocol):
    """What the loop needs of :class:`dancempc.controller.Controller`."""

    def calibrate(self, samples: Iterable[ImuSample]) -> bool:
        """Collect calibration samples; True once calibrated."""

    def observe(self, sample: ImuSample) -> None:
        """One IMU sample after calibration."""

    def tick(self, t_s: float, base: BaseState) -> Any:
        """One control tick; returns a Command (``velocity_world``, ``velocity_body``, ``mode``)."""


class Source(Protocol):
    """What the loop needs of an IMU source (:class:`~dancempc.runtime.links.Uplink`)."""

    def start(self, tick: int | None) -> None:
        """The next read belongs to control tick ``tick`` (None: calibration)."""

    def read(self, timeout_s: float) -> list[ImuSample]:
        """Samples arrived since the last read."""

    def base_state(self) -> BaseState | None:
        """Latest odometry, or None."""


class Sink(Protocol):
    """What the loop needs of a drive sink."""

    def send(self, command: Any) -> None:
        """Send one command."""

    def send_twist(self, t_s: float, twist_body: np.ndarray, mode: str) -> None:
        """Send a bare twist (the final stop)."""


@dataclass
class LoopResult:
    """What one served run produced.

    Attributes
    ----------
    rows
        One row per tick (the controller's record, as ``row_of`` made it).
    tick_time_s
        Wall time from each tick's start to its command sent [s].
    period_s
        Wall time between consecutive tick starts [s] (first entry: NaN).
    deadline_miss
        Whether each tick sent its command after its slot ended.
    samples_per_tick
        IMU samples read at each tick.
    calibration_wall_s
        Wall time the calibration took [s].
    wall_s
        Wall time from music time 0 to the end of the last tick [s].
    interrupted
        True if Ctrl-C (or SIGTERM) ended the run early.
    imu_samples
        Every IMU sample observed after calibration, with its music time: ``(t_music_s, sample)``.
    epoch_s
        UNIX time [s] at music time 0.
    """

    rows: list[Sequence[Any]] = field(default_factory=list)
    tick_time_s: list[float] = field(default_factory=list)
    period_s: list[float] = field(default_factory=list)
    deadline_miss: list[bool] = field(default_factory=list)
    samples_per_tick: list[int] = field(default_factory=list)
    calibration_wall_s: float = 0.0
    wall_s: float = 0.0
    interrupted: bool = False
    imu_samples: list[tuple[float, ImuSample]] = field(default_factory=list)
    epoch_s: float = 0.0

    @property
    def n_ticks(self) -> int:
        """Ticks run."""
        return len(self.rows)


class DeadReckoning:
    """The base state from the commands alone (a source without odometry): pose += cmd dt."""

    def __init__(self, pose0: np.ndarray, dt_s: float) -> None:
        self.pose = np.array(pose0, dtype=float)
        self.velocity = np.zeros(3)
        self.dt_s = dt_s

    def state(self) -> BaseState:
        """The current estimate."""
        return BaseState(pose=self.pose.copy(), velocity=self.velocity.copy())

    def command(self, velocity_world: np.ndarray) -> None:
        """Apply one tick of a world-frame command."""
        self.velocity = np.asarray(velocity_world, dtype=float).copy()
        self.pose = self.pose + self.velocity * self.dt_s


def run_loop(
    controller: ServedController,
    source: Source,
    sink: Sink,
    n_ticks: int,
    dt_s: float,
    row_of: Callable[[Any], Sequence[Any]],
    *,
    pacer: Pacer | None = None,
    clock: Callable[[], float] = time.perf_counter,
    pose0: np.ndarray | None = None,
    calibration_timeout_s: float = 10.0,
    imu_wait_s: float = 60.0,
    on_tick: Callable[[int, Any, Sequence[Any]], None] | None = None,
    stop_when: Callable[[], bool] | None = None,
    result: LoopResult | None = None,
) -> LoopResult:
    """Calibrate, then run ``n_ticks`` control ticks (module docstring).

    Parameters
    ----------
    controller, source, sink
        The controller and the robot's links.
    n_ticks
        Ticks to run (fewer if interrupted or ``stop_when`` says so).
    dt_s
        Control period [s] (music time advances by it each tick).
    row_of
        Turns a command into its log row.
    pacer
        Sleeps between ticks (default: none, as fast as possible).
    clock
        Monotonic wall clock [s] for the timing statistics (injectable for tests).
    pose0
        Start pose for dead reckoning (a source without odometry).
    calibration_timeout_s
        Wall time allowed for calibration from the first IMU sample [s].
    imu_wait_s
        Wall time allowed for the first IMU sample to arrive [s].
    on_tick
        Called as ``on_tick(k, command, row)`` after each tick (logging).
    stop_when
        Checked before each tick; True ends the run (e.g. a replay that ran out).
    result
        Fill this result (so ``on_tick`` can read the timing so far); default a new one.

    Raises
    ------
    CalibrationError
        If no sample arrives within ``imu_wait_s``, the calibration does not complete within
        ``calibration_timeout_s`` of the first sample, or the source ends first.
    """
    pacer = pacer if pacer is not None else FreeRunPacer(dt_s, clock)
    result = result if result is not None else LoopResult()
    start = clock()
    first: float | None = None
    reads = 0
    last_t: float | None = None
    while True:
        source.start(None)
        batch = source.read(dt_s)
        reads += 1
        if batch:
            last_t = batch[-1].t_s
            if first is None:
                first = clock()
        if controller.calibrate(batch):
            break
        exhausted = bool(getattr(source, "exhausted", False))
        now = clock()
        if first is None and (exhausted or now - start > imu_wait_s):
            raise CalibrationError(
                f"no IMU sample arrived in {now - start:.3g} s (allowed {imu_wait_s:g} s): "
                "is the robot sending to this address?"
            )
        if first is not None and (exhausted or now - first > calibration_timeout_s):
            why = "the source ended" if exhausted else f"{calibration_timeout_s:g} s passed"
            raise CalibrationError(
                f"calibration did not complete: {why} after {reads} reads "
                "(the robot must stand still, untouched, and stream its IMU)"
            )
    result.calibration_wall_s = clock() - start
    t_sample0 = last_t if last_t is not None else 0.0
    reckoning = DeadReckoning(pose0 if pose0 is not None else np.zeros(3), dt_s)
    pacer.start()
    music0 = clock()
    result.epoch_s = time.time()
    previous_start = math.nan
    try:
        for k in range(n_ticks):
            if stop_when is not None and stop_when():
                break
            t_start = clock()
            deadline = pacer.deadline()
            source.start(k)
            samples = source.read(0.0)
            for sample in samples:
                controller.observe(sample)
                result.imu_samples.append((sample.t_s - t_sample0, sample))
            base = source.base_state()
            command = controller.tick(k * dt_s, base if base is not None else reckoning.state())
            sink.send(command)
            t_done = clock()
            reckoning.command(command.velocity_world)
            row = row_of(command)
            result.rows.append(row)
            result.tick_time_s.append(t_done - t_start)
            result.period_s.append(t_start - previous_start)
            result.deadline_miss.append(t_done > deadline)
            result.samples_per_tick.append(len(samples))
            previous_start = t_start
            if on_tick is not None:
                on_tick(k, command, row)
            pacer.wait()
    except KeyboardInterrupt:
        result.interrupted = True
        log.warning("serve: interrupted after %d ticks; braking", result.n_ticks)
    finally:
        sink.send_twist(result.n_ticks * dt_s, np.zeros(3), "stop")
    result.wall_s = clock() - music0
    return result
