"""Small value types shared by the sensor, estimator, plant and controller (no behaviour)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["BaseState", "ImuSample"]


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample in the IMU frame (x forward, y left, z up on the torso disk).

    Attributes
    ----------
    t_s
        Timestamp [s] (may carry jitter).
    gyro_radps
        Angular rate (3,) [rad/s].
    acc_mps2
        Specific force (3,) [m/s^2]; +g along z at rest.
    base_yaw_rate_radps
        The base's own yaw rate from odometry [rad/s], for the twist channel.
    base_accel_body_mps2
        The base's commanded/known acceleration in the body frame (3,): ax, ay [m/s^2] and the
        yaw acceleration alpha [rad/s^2] (as ``BaseState.accel`` and the odometry packet), for
        self-motion compensation (which subtracts ax, ay only) and robot-aware rest; zeros if
        unknown.
    """

    t_s: float
    gyro_radps: np.ndarray
    acc_mps2: np.ndarray
    base_yaw_rate_radps: float = 0.0
    base_accel_body_mps2: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class BaseState:
    """What the controller needs from the base's odometry at a control tick (world frame).

    Attributes
    ----------
    pose
        (x [m], y [m], theta [rad]).
    velocity
        (vx [m/s], vy [m/s], omega [rad/s]).
    accel
        (ax [m/s^2], ay [m/s^2], alpha [rad/s^2]) over the last control period; used only by
        self-motion compensation (``estimator.self_motion_compensation``); zeros if unknown.
    """

    pose: np.ndarray
    velocity: np.ndarray
    accel: np.ndarray = field(default_factory=lambda: np.zeros(3))
