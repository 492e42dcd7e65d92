"""The paper's corrector: velocity blending (8), integration (14) and cumulative offset (15).

At each control tick k (period dt)::

    q_d      = (x_d(t+dt) - x_d(t)) / dt              desired velocity over the tick (exact)
    q        = (1 - k1) q_d + k1 q_h   on axes where state judgement accepts the human force,
               q_d elsewhere                                                          (8)
    x_t+dt   = x_t + q dt                                                             (14)
    Delta_k  = (q - q_d) dt,  offset = sum of Delta_j, j < k
    x_i      = x_di + offset for every later waypoint i                               (15)

The command sent to the base is ``q``; the corrected reference is the desired path shifted by the
accumulated offset, and the offset is kept for ever (the paper has no recovery).
"""

from __future__ import annotations

import numpy as np

from dancempc.config import PaperConfig
from dancempc.correctors.base import CorrectorInput, CorrectorOutput, blend_velocity
from dancempc.reference import Reference

__all__ = ["PaperCorrector"]


class PaperCorrector:
    """Eqs. (8), (14), (15) of Liu et al. 2016 (implements :class:`Corrector`).

    Parameters
    ----------
    config
        ``corrector.paper``: the blending weight ``k1``.
    reference
        The music-timed desired path.
    dt_s
        Control period [s].
    """

    def __init__(self, config: PaperConfig, reference: Reference, dt_s: float) -> None:
        self.config = config
        self.reference = reference
        self.dt_s = dt_s
        self.reset(reference.start_pose)

    def reset(self, pose0: np.ndarray) -> None:
        """Start at music time 0 with no offset."""
        self._offset = np.zeros(3)
        self._pose = np.array(pose0, dtype=float)

    @property
    def offset(self) -> np.ndarray:
        """The accumulated deviation (sum of Delta_j) [m, m, rad]."""
        return self._offset.copy()

    @property
    def integrated_pose(self) -> np.ndarray:
        """Eq. (14): the pose obtained by integrating the commanded velocity."""
        return self._pose.copy()

    def corrected_waypoints(self, t_s: float) -> np.ndarray:
        """Eq. (15): the routine's waypoints with every later one shifted by the offset."""
        points = self.reference.waypoints.copy()
        later = self.reference.waypoint_times_s > t_s
        points[later] += self._offset
        return points

    def step(self, inp: CorrectorInput) -> CorrectorOutput:
        """One tick of eqs. (8), (14), (15)."""
        t, dt = inp.t_s, self.dt_s
        pose_ref = self.reference.pose(t) + self._offset
        q_desire = self.reference.mean_velocity(t, t + dt)
        q = blend_velocity(
            q_desire, inp.q_human, inp.human_active, self.config.k1, float(inp.pose[2])
        )
        self._offset = self._offset + (q - q_desire) * dt
        self._pose = self._pose + q * dt
        return CorrectorOutput(cmd=q, pose_ref=pose_ref)
