"""The Corrector protocol shared by the paper corrector and the MPC corrector."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dancempc.correctors.status import SolverStatus

__all__ = ["Corrector", "CorrectorInput", "CorrectorOutput", "blend_velocity"]


@dataclass(slots=True)  # not frozen: a frozen __init__ costs 2x (issue 13)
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


@dataclass(slots=True)  # not frozen: a frozen __init__ costs 2x (issue 13)
class CorrectorOutput:
    """A corrector's decision for one tick.

    Attributes
    ----------
    cmd
        Velocity command (vx [m/s], vy [m/s], omega [rad/s]), world frame.
    pose_ref
        The corrected reference pose being tracked (x, y, theta).
    solve_time_s, status, iterations, fallback
        Solver bookkeeping (paper mode: 0, ``SolverStatus.NONE``, 0, "").
    """

    cmd: np.ndarray
    pose_ref: np.ndarray
    solve_time_s: float = 0.0
    status: SolverStatus = SolverStatus.NONE
    iterations: int = 0
    fallback: str = ""


class Corrector(Protocol):
    """A trajectory corrector: one decision per control tick, explicit state, no plant access."""

    def reset(self, pose0: np.ndarray) -> None:
        """Start over from pose ``pose0`` (x, y, theta) at music time 0."""

    def step(self, inp: CorrectorInput) -> CorrectorOutput:
        """Return the velocity command and the corrected reference for this tick."""


def blend_velocity(
    q_desire: np.ndarray,
    q_human: np.ndarray,
    active_body: np.ndarray,
    k1: float,
    theta_rad: float,
) -> np.ndarray:
    """Eq. (8) per body axis: ``(1 - k1) q_d + k1 q_h`` where active, ``q_d`` elsewhere.

    ``q_desire`` and ``q_human`` are world-frame (vx, vy, omega); ``active_body`` flags the body
    axes (x, y, twist) whose human force is accepted. The blend is done in the body frame at heading
    ``theta_rad`` and rotated back, so a flag means the same at any heading. Returns world frame.
    """
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    to_body = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    qd_b = to_body @ np.asarray(q_desire, dtype=float)
    qh_b = to_body @ np.asarray(q_human, dtype=float)
    blended = np.where(active_body, (1.0 - k1) * qd_b + k1 * qh_b, qd_b)
    return to_body.T @ blended
