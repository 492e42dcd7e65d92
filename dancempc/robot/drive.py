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


_EYE3 = np.eye(3)


def rotation_world_to_body(theta_rad: float) -> np.ndarray:
    """3x3 map of a world-frame twist (vx, vy, omega) to the body frame at heading theta [rad]."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    # a copy of the identity with four entries set: the nested-list constructor's values and
    # layout (C order) at a third of its cost; every tick builds a few of these
    rot = _EYE3.copy()
    rot[0, 0] = c
    rot[0, 1] = s
    rot[1, 0] = -s
    rot[1, 1] = c
    return rot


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

    Each step the command is saturated to the speed limit (the whole vector scaled, so the
    direction of motion is kept; NaN or infinite commands count as 0), the first-order lag
    ``tau dw/dt = w_cmd - w`` is solved exactly over the step, the change is scaled so no wheel
    accelerates faster than the limit, and the result is saturated again. So, whatever the command,
    ``|w| <= wheel_speed_limit_radps`` and ``|dw/dt| <= wheel_accel_limit_radps2`` hold exactly.

    Parameters
    ----------
    drive
        The drive whose limits apply.
    """

    def __init__(self, drive: Drive) -> None:
        self.drive = drive
        self._speeds = [0.0] * drive.n_wheels
        self._previous = [0.0] * drive.n_wheels  # speeds before the last step
        self._last_dt = 1.0
        self._speed_limit = float(drive.wheel_speed_limit_radps)
        self._accel_limit = float(drive.wheel_accel_limit_radps2)
        self._tau = float(drive.config.motor_time_constant_s)
        self._gain_dt = -1.0
        self._gain = 1.0

    @property
    def speeds_radps(self) -> np.ndarray:
        """Current wheel speeds [rad/s]."""
        return np.array(self._speeds)

    @property
    def accels_radps2(self) -> np.ndarray:
        """Wheel accelerations over the last step [rad/s^2]."""
        return (np.array(self._speeds) - np.array(self._previous)) / self._last_dt

    def state(self) -> tuple[float, ...]:
        """Every number a step reads and writes: speeds and previous speeds [rad/s], last dt [s]."""
        return (*self._speeds, *self._previous, self._last_dt)

    def reset(self, speeds_radps: np.ndarray | None = None) -> None:
        """Set the wheel speeds (default: at rest), saturated to the limit."""
        n = self.drive.n_wheels
        if speeds_radps is None:
            self._speeds = [0.0] * n
        else:
            self._speeds = self.saturate_speed(np.asarray(speeds_radps, dtype=float)).tolist()
        self._previous = list(self._speeds)

    def saturate_speed(self, speeds_radps: np.ndarray) -> np.ndarray:
        """Scale a wheel-speed vector so no wheel exceeds the limit; NaN/inf become 0."""
        speeds = np.where(np.isfinite(speeds_radps), speeds_radps, 0.0)
        peak = float(np.max(np.abs(speeds))) if speeds.size else 0.0
        limit = self._speed_limit
        return speeds * (limit / peak) if peak > limit else speeds

    def step(self, cmd_speeds_radps: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance the motors by ``dt_s`` [s] toward a command; return the new wheel speeds.

        Raises
        ------
        ValueError
            If ``dt_s`` is not a positive finite number.
        """
        return np.array(self.step_list(np.asarray(cmd_speeds_radps, dtype=float).tolist(), dt_s))

    def step_list(self, cmd_speeds_radps: list[float], dt_s: float) -> list[float]:
        """:meth:`step` on plain lists (the plant's inner loop: no numpy temporaries)."""
        if dt_s != self._gain_dt:
            if not (dt_s > 0.0 and math.isfinite(dt_s)):
                raise ValueError(f"dt_s must be a positive finite time step [s], got {dt_s!r}")
            self._gain = 1.0 if self._tau <= 0.0 else -math.expm1(-dt_s / self._tau)
            self._gain_dt = dt_s
        limit = self._speed_limit
        cmd = cmd_speeds_radps
        if not math.isfinite(sum(cmd)):
            cmd = [c if math.isfinite(c) else 0.0 for c in cmd]
        peak = max(map(abs, cmd))
        if peak > limit:
            scale = limit / peak
            cmd = [c * scale for c in cmd]
        old = self._speeds
        gain = self._gain
        delta = [gain * (c - w) for c, w in zip(cmd, old)]  # noqa: B905 - same length
        peak = max(map(abs, delta))
        a_max = self._accel_limit * dt_s
        if peak > a_max:
            scale = a_max / peak
            delta = [x * scale for x in delta]
        new = [w + x for w, x in zip(old, delta)]  # noqa: B905 - same length
        peak = max(map(abs, new))
        if peak > limit:
            scale = limit / peak
            new = [w * scale for w in new]
        self._previous = old
        self._last_dt = dt_s
        self._speeds = new
        return new
