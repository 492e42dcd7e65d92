"""The robot I/O protocols: what a real-time runtime needs from a robot (not a simulation).

A simulated robot is a :class:`~dancempc.robot.base.Plant` (reset, step, state, linearize: the
simulation advances it). A real robot runs by itself; the runtime only reads its uplink
(:class:`ImuSource`: IMU samples and the base's odometry, one stream) and sends commands to its
drive (:class:`DriveSink`).
Frames and units as everywhere (REP-103: x forward, y left, z up; SI units, radians).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

from dancempc.types import BaseState, ImuSample

if TYPE_CHECKING:
    from dancempc.controller import Command

__all__ = ["DriveSink", "ImuSource"]


class ImuSource(Protocol):
    """The robot's uplink: IMU samples and odometry (a UDP socket, a serial line, a log)."""

    def read(self, timeout_s: float) -> list[ImuSample]:
        """The samples that arrived since the last call, in time order.

        Waits at most ``timeout_s`` [s] for the first one (0: do not wait); an empty list when
        none came. A malformed packet is counted and dropped, never raised.
        """

    def base_state(self) -> BaseState | None:
        """The latest odometry (world frame), or None if none arrived yet."""

    def close(self) -> None:
        """Release the stream."""


class DriveSink(Protocol):
    """The base's drive: takes the commands."""

    def send(self, command: Command) -> None:
        """Send one tick's command (never blocks for long)."""

    def close(self) -> None:
        """Stop the base and release the link."""
