"""The passivity controller's twist port with no partner torque (issue 19, session 12).

A known defect, left to the owner of PassivityController (the lead, session 12): the twist port
counts the lower bound ``tau omega - dF arm |omega|`` of the power, so with no torque estimated
(``tau = 0``, every partner scenario) every radian the robot turns on its own costs
``dF arm`` = 0.75 J/rad and nothing ever credits it back: the whole run may turn at most
``(E0 / 2) / (dF arm)`` = 0.33 rad (E0 0.5 J, dF 3 N, arm 0.25 m). In closed loop
(``partners/default``, MPC) the tank reaches its floor at 0.88 s after the force objective turned
the base 0.34 rad, and every yaw command after it is zeroed: the heading stays 0.341 rad off for
the rest of the run (the 0.33 rad RMS of the strict xfail in tests/test_force_objective.py), and
the zeroed yaw rate of a coordinated plan makes about half of the supervisor's wheel-acceleration
clips there.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.following import PassivityController

DT = 0.02


def _turned_rad(omega_radps: float, duration_s: float) -> float:
    """Total rotation the controller passes for a yaw command held ``duration_s`` with no torque."""
    pc = PassivityController(0.5, split=True, force_uncertainty_n=3.0, storage_max_j=2.0)
    force = np.zeros(3)  # no planar force, no torque: a partner who does not turn the dancer
    turned = 0.0
    for _ in range(int(round(duration_s / DT))):
        cmd = pc.limit(force, np.array([0.0, 0.0, omega_radps]), DT).cmd_world
        pc.observe(force, cmd, DT)  # the base does what it is told
        turned += abs(float(cmd[2])) * DT
    return turned


def test_the_twist_budget_is_what_the_docstring_says():
    """Today's behaviour, pinned: 0.5 rad/s for 4 s (2 rad asked) passes (E0/2)/(dF arm) rad."""
    budget = (0.5 / 2.0) / (3.0 * 0.25)
    assert math.isclose(_turned_rad(0.5, 4.0), budget, rel_tol=0.05)


@pytest.mark.xfail(
    strict=True,
    reason="known (issue 19, session 12, H19): with no torque the twist port's robust lower "
    "bound pays dF arm per radian and is never credited, so a run may turn at most 0.33 rad; "
    "PassivityController is the lead's this session",
)
@settings(max_examples=10, deadline=None)
@given(
    omega=st.floats(min_value=0.2, max_value=1.5),
    duration=st.floats(min_value=2.0, max_value=8.0),
)
def test_a_partner_without_torque_does_not_stop_the_dancer_turning(omega, duration):
    """No torque at all (tau = 0 every tick): the robot's own turning takes no energy from a
    person who holds no torque, so the yaw command passes for at least 90 % of the rotation
    asked, whatever the rate and the run's length."""
    assert _turned_rad(omega, duration) >= 0.9 * omega * duration
