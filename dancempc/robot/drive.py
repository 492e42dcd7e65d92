"""Wheel drives: body twist <-> wheel speeds, wheel limits and the motor response.

Body frame: x forward, y left, z up. A body twist is (vx [m/s], vy [m/s], omega [rad/s]); wheel
speeds are wheel angular speeds [rad/s]: ``wheel_speeds = jacobian_body @ twist_body``.

- ``omni3``: three omni wheels at 90, 210 and 330 deg around the centre at ``base_radius_m``,
  rolling tangentially.
- ``mecanum4``: four mecanum wheels (front-left, front-right, rear-left, rear-right), rollers at
  45 deg, at (+-half_length_m, +-half_width_m).
- ``differential``: two wheels (left, right) at +-half_width_m; it cannot move sideways
  (``lateral_constraint_body`` gives the row that must be zero).

The motor model follows a commanded wheel-speed vector with a first-order lag; it saturates the
speed at ``wheel_speed_limit_radps`` and the acceleration at ``wheel_accel_limit_radps2`` by scaling
the whole vector, so the direction of motion is kept and no wheel ever exceeds its limit.
"""

from __future__ import annotations

import math

import numpy as np

from dancempc.config import DriveConfig

__all__ = ["Drive", "MotorModel", "rotation_world_to_body"]


def rotation_world_to_body(theta_rad: float) -> np.ndarray:
    """3x3 map of a world-frame twist (vx, vy, omega) to the body frame at heading theta [rad]."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


class Drive:
    """Wheel kinematics and limits of one drive.

    Parameters
    ----------
    config
        The drive section of an experiment.
    """

    def __init__(self, config: DriveConfig) -> None:
        self.config = config
        self.kind = config.kind
        r = config.wheel_radius_m
        if config.kind == "omni3":
            angles = np.deg2rad([90.0, 210.0, 330.0])
            jac = np.column_stack(
                [-np.sin(angles), np.cos(angles), np.full(3, config.base_radius_m)]
            )
        elif config.kind == "mecanum4":
            k = config.half_length_m + config.half_width_m
            jac = np.array(
                [[1.0, -1.0, -k], [1.0, 1.0, k], [1.0, 1.0, -k], [1.0, -1.0, k]], dtype=float
            )
        else:
            b = config.half_width_m
            jac = np.array([[1.0, 0.0, -b], [1.0, 0.0, b]])
        self._jacobian = jac / r
        self._jacobian.setflags(write=False)
        self._pinv = np.linalg.pinv(self._jacobian)

    @property
    def jacobian_body(self) -> np.ndarray:
        """(n_wheels, 3) map of a body twist to wheel speeds [rad/s]."""
        return self._jacobian

    @property
    def n_wheels(self) -> int:
        """Number of driven wheels."""
        return int(self._jacobian.shape[0])

    @property
    def holonomic(self) -> bool:
        """Whether the drive can move sideways."""
        return self.kind != "differential"

    @property
    def lateral_constraint_body(self) -> np.ndarray | None:
        """Row ``c`` with ``c @ twist_body == 0`` for a non-holonomic drive, else None."""
        return None if self.holonomic else np.array([0.0, 1.0, 0.0])

    @property
    def wheel_speed_limit_radps(self) -> float:
        """Wheel speed limit [rad/s]."""
        return self.config.wheel_speed_limit_radps

    @property
    def wheel_accel_limit_radps2(self) -> float:
        """Wheel acceleration limit [rad/s^2]."""
        return self.config.wheel_accel_limit_radps2

    def jacobian_world(self, theta_rad: float) -> np.ndarray:
        """(n_wheels, 3) map of a world-frame twist to wheel speeds at heading theta [rad]."""
        return self._jacobian @ rotation_world_to_body(theta_rad)

    def wheel_speeds(self, twist_body: np.ndarray) -> np.ndarray:
        """Wheel speeds [rad/s] for a body twist (vx, vy, omega)."""
        return self._jacobian @ np.asarray(twist_body, dtype=float)

    def body_twist(self, wheel_speeds_radps: np.ndarray) -> np.ndarray:
        """Body twist (least squares; exact for a consistent wheel-speed vector)."""
        return self._pinv @ np.asarray(wheel_speeds_radps, dtype=float)

    def wheel_speed_ratio(self, twist_body: np.ndarray) -> float:
        """Largest |wheel speed| / limit for a body twist."""
        return float(np.max(np.abs(self.wheel_speeds(twist_body)))) / self.wheel_speed_limit_radps


class MotorModel:
    """Wheel motors: first-order response to a wheel-speed command, with speed and accel limits.

    Parameters
    ----------
    drive
        The drive whose limits apply.
    """

    def __init__(self, drive: Drive) -> None:
        self.drive = drive
        self._speeds = np.zeros(drive.n_wheels)
        self._accels = np.zeros(drive.n_wheels)

    @property
    def speeds_radps(self) -> np.ndarray:
        """Current wheel speeds [rad/s]."""
        return self._speeds.copy()

    @property
    def accels_radps2(self) -> np.ndarray:
        """Wheel accelerations over the last step [rad/s^2]."""
        return self._accels.copy()

    def reset(self, speeds_radps: np.ndarray | None = None) -> None:
        """Set the wheel speeds (default: at rest), saturated to the limit."""
        self._speeds = (
            np.zeros(self.drive.n_wheels)
            if speeds_radps is None
            else self.saturate_speed(np.asarray(speeds_radps, dtype=float))
        )
        self._accels = np.zeros(self.drive.n_wheels)

    def saturate_speed(self, speeds_radps: np.ndarray) -> np.ndarray:
        """Scale a wheel-speed vector so no wheel exceeds the limit; NaN/inf become 0."""
        speeds = np.where(np.isfinite(speeds_radps), speeds_radps, 0.0)
        peak = float(np.max(np.abs(speeds))) if speeds.size else 0.0
        limit = self.drive.wheel_speed_limit_radps
        return speeds * (limit / peak) if peak > limit else speeds

    def step(self, cmd_speeds_radps: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance the motors by ``dt_s`` [s] toward a command; return the new wheel speeds."""
        target = self.saturate_speed(np.asarray(cmd_speeds_radps, dtype=float))
        tau = self.drive.config.motor_time_constant_s
        gain = 1.0 if tau <= 0.0 else -math.expm1(-dt_s / tau)
        delta = gain * (target - self._speeds)
        a_max = self.drive.wheel_accel_limit_radps2 * dt_s
        peak = float(np.max(np.abs(delta)))
        if peak > a_max:
            delta *= a_max / peak
        new = self.saturate_speed(self._speeds + delta)
        self._accels = (new - self._speeds) / dt_s
        self._speeds = new
        return new.copy()
