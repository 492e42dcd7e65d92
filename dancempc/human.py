"""The person at the handle: scripted force windows and a reactive leading partner.

Forces are in the robot's body frame at the handle: (fx [N], fy [N], tz [N m]). A push from
behind is +fx, a pull is -fx.
"""

from __future__ import annotations

import math

import numpy as np

from dancempc.config import ForceWindow, HumanConfig, LeadingPartnerConfig
from dancempc.errors import ConfigError
from dancempc.reference import Reference
from dancempc.robot.base import PlantState
from dancempc.robot.drive import rotation_world_to_body

__all__ = ["Human", "LeadingPartner", "ScriptedHuman", "make_human", "window_envelope"]


def window_envelope(window: ForceWindow, t_s: float) -> float:
    """Trapezoidal envelope in [0, 1] of one window at time t [s]."""
    u = t_s - window.start_s
    if u < 0.0 or u > window.duration_s:
        return 0.0
    if window.ramp_s <= 0.0:
        return 1.0
    return min(1.0, u / window.ramp_s, (window.duration_s - u) / window.ramp_s)


class ScriptedHuman:
    """The sum of scripted force windows, independent of what the robot does."""

    def __init__(self, windows: list[ForceWindow]) -> None:
        self.windows = list(windows)
        self._directions = []
        for w in self.windows:
            norm = math.hypot(*w.direction)
            self._directions.append(np.array(w.direction) / norm if norm > 0.0 else np.zeros(2))

    def force_body(self, t_s: float, state: PlantState) -> np.ndarray:
        """Handle force (fx, fy, tz) at time t."""
        total = np.zeros(3)
        for window, direction in zip(self.windows, self._directions, strict=True):
            e = window_envelope(window, t_s)
            if e > 0.0:
                total[:2] += e * window.magnitude_n * direction
                total[2] += e * window.torque_nm
        return total


class LeadingPartner:
    """A partner who dances their own path and pulls the robot toward it through an impedance.

    Their path is the music-timed reference, scaled about its start by ``scale``, shifted by
    ``offset_m`` and ``time_shift_s`` ahead. The force is ``K (p_h - p) + D (v_h - v)`` at the
    handle, saturated at ``force_limit_n``, plus any scripted windows.
    """

    def __init__(
        self, config: LeadingPartnerConfig, reference: Reference, windows: list[ForceWindow]
    ) -> None:
        self.config = config
        self.reference = reference
        self._scripted = ScriptedHuman(windows)
        self._origin = reference.start_pose[:2]

    def intended_position(self, t_s: float) -> np.ndarray:
        """The partner's own intended position (x, y) [m] at time t."""
        cfg = self.config
        p = self.reference.pose(t_s + cfg.time_shift_s)[:2]
        return self._origin + cfg.scale * (p - self._origin) + np.array(cfg.offset_m)

    def intended_velocity(self, t_s: float) -> np.ndarray:
        """The partner's own intended velocity (vx, vy) [m/s] at time t."""
        return self.config.scale * self.reference.velocity(t_s + self.config.time_shift_s)[:2]

    def force_body(self, t_s: float, state: PlantState) -> np.ndarray:
        """Impedance force toward the partner's path, in the robot's body frame."""
        cfg = self.config
        error = self.intended_position(t_s) - state.pose[:2]
        rate = self.intended_velocity(t_s) - state.velocity[:2]
        f_world = cfg.stiffness_n_per_m * error + cfg.damping_ns_per_m * rate
        norm = float(np.hypot(*f_world))
        if norm > cfg.force_limit_n:
            f_world *= cfg.force_limit_n / norm
        f_body = rotation_world_to_body(float(state.pose[2])) @ np.array([*f_world, 0.0])
        return f_body + self._scripted.force_body(t_s, state)


Human = ScriptedHuman | LeadingPartner


def make_human(config: HumanConfig, reference: Reference) -> Human:
    """Build the person an experiment describes."""
    if config.kind == "leading":
        if config.leading is None:
            raise ConfigError([("human.leading", None, "required when human.kind is 'leading'")])
        return LeadingPartner(config.leading, reference, config.windows)
    return ScriptedHuman(config.windows)
