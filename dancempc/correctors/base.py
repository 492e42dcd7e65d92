"""The Corrector protocol shared by the paper corrector and the MPC corrector."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

__all__ = ["Corrector", "CorrectorInput", "CorrectorOutput"]


@dataclass(frozen=True)
class CorrectorInput:
    """What a corrector sees at one control tick (world frame unless named otherwise).

    Attributes
    ----------
    t_s
        Music time [s] (0 at the start of the routine).
    pose
        Measured base pose (x [m], y [m], theta [rad]) from odometry.
    velocity
        Measured base velocity (vx [m/s], vy [m/s], omega [rad/s]), world frame.
    q_human
        Human-induced velocity from the admittance (eq. 13), rotated to the world frame.
    human_active
        Per axis (x, y, twist): whether state judgement accepts the human's force.
    force_body
        Accepted estimated human force (fx [N], fy [N], tz [N m]) in the body frame.
    torso_rad
        Estimated relative torso tilt (roll, pitch, twist) [rad].
    """

    t_s: float
    pose: np.ndarray
    velocity: np.ndarray
    q_human: np.ndarray
    human_active: np.ndarray
    force_body: np.ndarray = field(default_factory=lambda: np.zeros(3))
    torso_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class CorrectorOutput:
    """A corrector's decision for one tick.

    Attributes
    ----------
    cmd
        Velocity command (vx [m/s], vy [m/s], omega [rad/s]), world frame.
    pose_ref
        The corrected reference pose being tracked (x, y, theta).
    solve_time_s, status, iterations, fallback
        Solver bookkeeping (paper mode: 0, "none", 0, "").
    """

    cmd: np.ndarray
    pose_ref: np.ndarray
    solve_time_s: float = 0.0
    status: str = "none"
    iterations: int = 0
    fallback: str = ""


class Corrector(Protocol):
    """A trajectory corrector: one decision per control tick, explicit state, no plant access."""

    def reset(self, pose0: np.ndarray) -> None:
        """Start over from pose ``pose0`` (x, y, theta) at music time 0."""

    def step(self, inp: CorrectorInput) -> CorrectorOutput:
        """Return the velocity command and the corrected reference for this tick."""
