"""Self-motion compensation: the torso tilt the robot's own accelerations cause.

The base's accelerations tilt the spring-mounted torso just as the person does. A linear torso
model about upright (from the plant's ``linearize()``: Pinocchio's derivatives, or the linear
plant's parameters) driven by the base's measured body acceleration predicts that tilt; subtracting
it from the relative angles leaves the tilt the person causes.
"""

from __future__ import annotations

import numpy as np

from dancempc.discretize import zoh

__all__ = ["SelfMotionModel"]


class SelfMotionModel:
    """Discrete-time prediction of the torso tilt caused by the base's own acceleration.

    Parameters
    ----------
    a_c
        (6, 6) continuous torso dynamics, states (roll, pitch, twist, rates).
    b_accel_c
        (6, 3) input matrix of the base's body acceleration (ax, ay, alpha).
    dt_s
        Update period [s] (the control period).
    """

    def __init__(self, a_c: np.ndarray, b_accel_c: np.ndarray, dt_s: float) -> None:
        self._ad, self._bd = zoh(a_c, b_accel_c, dt_s)
        self._x = np.zeros(a_c.shape[0])

    def reset(self) -> None:
        """Torso upright and at rest."""
        self._x[:] = 0.0

    @property
    def tilt_rad(self) -> np.ndarray:
        """Predicted (roll, pitch, twist) [rad]."""
        return self._x[:3].copy()

    def step(self, base_accel_body: np.ndarray) -> np.ndarray:
        """Advance one period under the base's body acceleration; return the predicted tilt."""
        self._x = self._ad @ self._x + self._bd @ np.asarray(base_accel_body, dtype=float)
        return self._x[:3].copy()
