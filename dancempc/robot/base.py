"""The Plant protocol: what the closed-loop runner needs from any simulated robot."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dancempc.types import ImuSample

__all__ = ["Plant", "PlantState"]


@dataclass(frozen=True)
class PlantState:
    """The plant's true state after a step (ground truth, for logging and metrics).

    Attributes
    ----------
    t_s
        Plant time [s].
    pose
        Base pose x [m], y [m], theta [rad] in the world frame.
    velocity
        Base velocity vx [m/s], vy [m/s], omega [rad/s] in the world frame.
    accel
        Base acceleration ax, ay [m/s^2], alpha [rad/s^2] in the world frame.
    torso_rad
        Torso joint angles roll, pitch, twist [rad] relative to the base.
    torso_rate_radps
        Their rates [rad/s].
    wheel_speeds_radps
        Actual wheel speeds [rad/s].
    wheel_accels_radps2
        Actual wheel accelerations [rad/s^2] (over the last step).
    """

    t_s: float
    pose: np.ndarray
    velocity: np.ndarray
    accel: np.ndarray
    torso_rad: np.ndarray
    torso_rate_radps: np.ndarray
    wheel_speeds_radps: np.ndarray
    wheel_accels_radps2: np.ndarray


class Plant(Protocol):
    """A simulated robot: base that follows a velocity command, torso on springs, an IMU."""

    def reset(self, pose0: np.ndarray) -> PlantState:
        """Put the robot at rest at ``pose0`` (x, y, theta), torso upright; return its state."""

    def step(
        self, cmd_world: np.ndarray, handle_force_body: np.ndarray, duration_s: float
    ) -> list[ImuSample]:
        """Advance ``duration_s`` [s] under a world-frame velocity command (vx, vy, omega).

        ``handle_force_body`` (fx [N], fy [N], tz [N m]) is the person's force and torque at the
        handle, body frame, held for the whole step. Returns the IMU samples that fell due.
        """

    @property
    def state(self) -> PlantState:
        """Current true state."""

    def linearize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous torso model about upright: ``(A, B_accel, B_force)``.

        States (roll, pitch, twist) [rad] and rates [rad/s]; inputs the base's body acceleration
        (ax, ay [m/s^2], alpha [rad/s^2]) and the handle force (fx, fy [N], tz [N m]).
        """
