"""From relative torso angles to the human's force and the velocity they ask for.

- :class:`ForceMap` -- eq. (12), the saturating angle-to-force map. Pitch maps to a force along
  body x, roll to body y (a positive roll tilts the top toward -y, so ``fy = -map(roll)``), twist to
  a torque about z.
- :class:`IntentGate` -- the paper's state judgement as a small state machine per axis
  (idle -> dwell -> active, with hysteresis): a sudden, short force does not start a robot at rest,
  and a transient twist does not rotate it while it steps.
- :class:`Admittance` -- eq. (13), ``F = M q'' + D q'`` per axis, discretised exactly at the control
  period (zero-order hold on the force).
"""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np

from dancempc.config import AdmittanceConfig, ForceMapConfig, GateConfig
from dancempc.floats import three_floats

__all__ = ["Admittance", "AxisState", "ForceMap", "IntentGate"]


class ForceMap:
    """Eq. (12): ``F = F_max (1 - exp(-|th| / th_c)) sign(th)``, ``|th|`` clipped to ``th_max``."""

    def __init__(self, config: ForceMapConfig) -> None:
        self.config = config
        self._f_max = np.array([config.force_max_n, config.force_max_n, config.torque_max_nm])
        self._theta_c = np.array([config.theta_c_rad, config.theta_c_rad, config.theta_c_twist_rad])
        self._axes = tuple(zip(self._f_max.tolist(), self._theta_c.tolist(), strict=True))
        self._theta_max = float(config.theta_max_rad)

    def force_body(self, relative_rad: np.ndarray) -> np.ndarray:
        """Map (roll, pitch, twist) [rad] to (fx [N], fy [N], tz [N m]) in the body frame.

        :meth:`axis_force` on Python floats (once a tick: numpy's per-call cost on three
        elements is most of the time), the same operations in the same order.
        """
        roll, pitch, twist = three_floats(relative_rad)
        theta_max = self._theta_max
        out = []
        for theta, (f_max, theta_c) in zip((pitch, -roll, twist), self._axes, strict=True):
            if theta != theta:  # NaN stays NaN, as through numpy
                magnitude = sign = theta
            else:
                magnitude = min(abs(theta), theta_max)
                sign = 1.0 if theta > 0.0 else (-1.0 if theta < 0.0 else 0.0)
            out.append(f_max * -math.expm1(-magnitude / theta_c) * sign)
        return np.array(out)

    def axis_force(self, theta_rad: np.ndarray) -> np.ndarray:
        """Apply eq. (12) to the angles driving (fx, fy, tz)."""
        magnitude = np.minimum(np.abs(theta_rad), self.config.theta_max_rad)
        return self._f_max * -np.expm1(-magnitude / self._theta_c) * np.sign(theta_rad)


class AxisState(IntEnum):
    """State of one axis of the gate."""

    IDLE = 0
    DWELL = 1
    ACTIVE = 2


_IDLE, _DWELL, _ACTIVE = int(AxisState.IDLE), int(AxisState.DWELL), int(AxisState.ACTIVE)


class IntentGate:
    """State judgement: a force is accepted only after it has lasted a dwell time.

    Per axis (x, y, twist): IDLE until ``|F|`` reaches the on-threshold, then DWELL; ACTIVE once the
    force has stayed above the on-threshold for the dwell time; back to IDLE when it falls below the
    off-threshold (hysteresis). The dwell is ``dwell_static_s`` when the robot is static (desired
    speed below ``static_speed_mps`` and no axis active), else ``dwell_moving_s`` for x and y and
    ``dwell_twist_s`` for twist.
    """

    def __init__(self, config: GateConfig) -> None:
        self.config = config
        # Python scalars: the per-axis state machine runs every tick (numpy's per-element
        # indexing and IntEnum comparisons cost more than the logic)
        self._on = [float(config.on_force_n), float(config.on_force_n), float(config.on_torque_nm)]
        self._off = [
            float(config.off_force_n),
            float(config.off_force_n),
            float(config.off_torque_nm),
        ]
        self._dwell_static = [float(config.dwell_static_s)] * 3
        self._dwell_moving = [
            float(config.dwell_moving_s),
            float(config.dwell_moving_s),
            float(config.dwell_twist_s),
        ]
        self.reset()

    def reset(self) -> None:
        """All axes idle."""
        self._state = [_IDLE, _IDLE, _IDLE]
        self._dwell_s = [0.0, 0.0, 0.0]

    @property
    def states(self) -> np.ndarray:
        """Per-axis :class:`AxisState` values."""
        return np.array(self._state, dtype=int)

    @property
    def active(self) -> np.ndarray:
        """Per-axis boolean: force accepted."""
        return np.array([s == _ACTIVE for s in self._state])

    def update(
        self, force_body: np.ndarray, desired_speed_mps: float, dt_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance one tick; return (accepted force, active flags).

        Parameters
        ----------
        force_body
            Estimated (fx [N], fy [N], tz [N m]).
        desired_speed_mps
            Speed of the music-timed reference now [m/s].
        dt_s
            Control period [s].
        """
        cfg = self.config
        forces = three_floats(force_body)
        magnitude = [abs(forces[0]), abs(forces[1]), abs(forces[2])]
        states, dwell_s = self._state, self._dwell_s
        static = desired_speed_mps < cfg.static_speed_mps and _ACTIVE not in states
        dwell = self._dwell_static if static else self._dwell_moving
        for axis in range(3):
            state = states[axis]
            if state == _ACTIVE:
                if magnitude[axis] < self._off[axis]:
                    states[axis] = _IDLE
            elif magnitude[axis] >= self._on[axis]:
                if state == _IDLE:
                    states[axis] = _DWELL
                    dwell_s[axis] = 0.0
                dwell_s[axis] += dt_s
                if dwell_s[axis] >= dwell[axis] - 1e-12:
                    states[axis] = _ACTIVE
            else:
                states[axis] = _IDLE
                dwell_s[axis] = 0.0
        # np.where(active, force_body, 0.0) and active, on the three floats
        a0, a1, a2 = states[0] == _ACTIVE, states[1] == _ACTIVE, states[2] == _ACTIVE
        accepted = np.array(
            (forces[0] if a0 else 0.0, forces[1] if a1 else 0.0, forces[2] if a2 else 0.0)
        )
        return accepted, np.array((a0, a1, a2))


class Admittance:
    """Eq. (13) per axis: ``F = M q'' + D q'``; state is the human velocity ``q_h'``.

    Exact discretisation at period dt for a force held constant over the period::

        v+ = a v + (1 - a) F / D,   a = exp(-D dt / M)
    """

    def __init__(self, config: AdmittanceConfig, dt_s: float) -> None:
        self.config = config
        self.dt_s = dt_s
        mass = np.array([config.mass_kg, config.mass_kg, config.inertia_kgm2])
        self.damping = np.array(
            [config.damping_ns_per_m, config.damping_ns_per_m, config.damping_nms_per_rad]
        )
        self._mass = mass
        self.time_constant_s = mass / self.damping
        self._a = np.exp(-dt_s / self.time_constant_s)
        self._coefficients()
        self._velocity = [0.0, 0.0, 0.0]

    def _coefficients(self) -> None:
        """Per axis ``(a, 1 - a, D)`` as floats, for :meth:`step`."""
        a = self._a.tolist()
        self._axes = tuple(zip(a, (1.0 - self._a).tolist(), self.damping.tolist(), strict=True))

    def reset(self) -> None:
        """Human velocity back to zero."""
        self._velocity = [0.0, 0.0, 0.0]

    def set_planar_damping(self, damping_ns_per_m: float) -> None:
        """Change the x and y damping [N s/m]: a variable admittance.

        Still passive for any D > 0: the storage M v^2 / 2 changes by F v - D v^2 <= F v.
        """
        if not damping_ns_per_m > 0.0:
            raise ValueError(f"damping must be > 0 [N s/m], got {damping_ns_per_m!r}")
        self.damping[:2] = damping_ns_per_m
        self.time_constant_s = self._mass / self.damping
        self._a = np.exp(-self.dt_s / self.time_constant_s)
        self._coefficients()

    @property
    def velocity_body(self) -> np.ndarray:
        """Current human velocity (vx [m/s], vy [m/s], omega [rad/s]), body frame."""
        return np.array(self._velocity)

    def step(self, force_body: np.ndarray) -> np.ndarray:
        """Advance one period under ``force_body``; return the new human velocity.

        ``a v + (1 - a) F / D`` per axis on Python floats: numpy's element-wise operations, in
        the same order, at a third of their cost on three elements.
        """
        self._velocity = [
            a * v + one_minus_a * f / d
            for (a, one_minus_a, d), v, f in zip(
                self._axes, self._velocity, three_floats(force_body), strict=True
            )
        ]
        return np.array(self._velocity)

    def steady_velocity(self, force_body: np.ndarray) -> np.ndarray:
        """Velocity the admittance settles at under a constant force: F / D."""
        return np.asarray(force_body, dtype=float) / self.damping
