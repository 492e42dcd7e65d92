"""The MPC's terminal cost from the discrete Riccati equation (issue 19).

The DARE solution is checked against its equation (residual), for stability of the closed loop
it implies, and for the property it exists for: with it a short horizon makes the first move an
infinitely long horizon would make (unconstrained).
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_mpc import Circle, Line, closed_loop  # the same references and stand-in plant

from dancempc.config import DriveConfig, MpcConfig, SolverConfig
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.mpc import MpcCorrector
from dancempc.correctors.qp import dare_terminal_cost
from dancempc.robot.drive import Drive

DT = 0.02
DRIVE = Drive(DriveConfig())


def _double_integrator(dt):
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.5 * dt * dt], [dt]])


@settings(max_examples=40, deadline=None)
@given(
    w_position=st.floats(min_value=0.0, max_value=500.0),
    w_heading=st.floats(min_value=0.0, max_value=100.0),
    w_velocity=st.floats(min_value=0.0, max_value=50.0),
    w_accel=st.floats(min_value=1e-3, max_value=5.0),
    dt=st.floats(min_value=0.001, max_value=0.05),
)
def test_terminal_cost_solves_the_riccati_equation(w_position, w_heading, w_velocity, w_accel, dt):
    """P = terminal + Q solves A'PA - P - A'PB (R + B'PB)^-1 B'PA + Q = 0 (1e-7 of |P|), is
    symmetric positive semi-definite and its gain stabilises the axis (spectral radius < 1)."""
    if w_position == 0.0 and w_heading == 0.0 and w_velocity == 0.0:
        w_position = 1.0  # the config needs one tracking weight
    cfg = MpcConfig(
        w_position=w_position, w_heading=w_heading, w_velocity=w_velocity, w_accel=w_accel,
        terminal_cost="dare",
    )  # fmt: skip
    terminal = dare_terminal_cost(cfg, dt)
    a, b = _double_integrator(dt)
    r = np.array([[w_accel]])
    for axis, w_pose in enumerate((w_position, w_position, w_heading)):
        q = np.diag([w_pose, w_velocity]) + 1e-9 * np.eye(2)
        p = terminal[axis] + q
        np.testing.assert_allclose(p, p.T, rtol=0, atol=1e-9 * max(1.0, np.abs(p).max()))
        assert np.linalg.eigvalsh(p).min() >= -1e-9 * np.abs(p).max()
        gain = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        residual = a.T @ p @ a - p - a.T @ p @ b @ gain + q
        assert np.abs(residual).max() <= 1e-7 * max(1.0, np.abs(p).max())
        assert max(abs(np.linalg.eigvals(a - b @ gain))) < 1.0


class Still:
    """A reference that stands at the origin."""

    duration_s = 60.0

    def pose(self, t):
        t = np.asarray(t, dtype=float)
        return np.zeros(t.shape + (3,))

    def velocity(self, t):
        return self.pose(t)


def _first_command(horizon, terminal_cost, pose0, w_terminal=80.0):
    cfg = MpcConfig(
        horizon=horizon, terminal_cost=terminal_cost, w_jerk=0.0, w_terminal=w_terminal,
        speed_limit_mps=5.0, yaw_rate_limit_radps=20.0,
    )  # fmt: skip
    solver = SolverConfig(backend="osqp", time_budget_s=10.0)
    c = MpcCorrector(cfg, solver, Still(), DRIVE, DT)
    c.reset(pose0)
    out = c.step(
        CorrectorInput(
            t_s=0.0, pose=pose0, velocity=np.zeros(3), q_human=np.zeros(3),
            human_active=np.zeros(3, dtype=bool),
        )
    )  # fmt: skip
    return out.cmd


@pytest.mark.parametrize("pose0", [(0.004, -0.003, 0.0), (-0.002, 0.0, 0.01)])
def test_short_horizon_with_riccati_tail_moves_like_a_long_one(pose0):
    """Unconstrained (a few mm off a still reference, no jerk weight): the first command of
    N = 10 with the DARE terminal cost is the first command of N = 150 (1 % of its size +
    1e-5); N = 10 with the weight terminal is further off."""
    pose0 = np.array(pose0)
    long = _first_command(150, "weight", pose0, w_terminal=0.0)
    dare = _first_command(10, "dare", pose0)
    weight = _first_command(10, "weight", pose0)
    size = float(np.abs(long).max())
    assert size > 1e-4
    assert np.abs(dare - long).max() <= 0.01 * size + 1e-5
    assert np.abs(weight - long).max() > np.abs(dare - long).max()


def test_weight_terminal_is_the_default():
    assert MpcConfig().terminal_cost == "weight"
    assert math.isfinite(MpcConfig().w_terminal)


CASES = {
    "circle": ((0.6, 0.6, None), (0.15, -0.1, 0.3)),
    "circle2": ((0.8, 0.5, None), (-0.1, 0.2, -0.2)),
    "line": ((None, None, 0.4), (0.0, 0.2, 0.4)),
    "line2": ((None, None, 0.3), (-0.2, -0.1, 0.0)),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_n10_with_riccati_tail_tracks_like_n25(case):
    """Closed loop (the kinematic stand-in plant of test_mpc), starting 10-25 cm and 0-0.4 rad off
    the reference, 4 s: N = 10 with the DARE terminal stays within 1 cm of N = 25's trajectory
    (weight terminal, the default) and at most 0.35 times as far from it as N = 10 with the
    weight terminal; its RMS tracking error is within 5 % of N = 25's."""
    (radius, rate, speed), pose0 = CASES[case]
    ref = Line(speed) if speed is not None else Circle(radius, rate)
    poses, rms = {}, {}
    for n, terminal in ((10, "weight"), (10, "dare"), (25, "weight")):
        cfg = MpcConfig(horizon=n, terminal_cost=terminal)
        c = MpcCorrector(cfg, SolverConfig(time_budget_s=10.0), ref, DRIVE, DT)
        poses[n, terminal] = closed_loop(c, 200, pose0=pose0)[0][:, :2]
        desired = ref.pose(np.arange(200) * DT)[:, :2]
        rms[n, terminal] = float(np.sqrt(np.mean(np.sum((poses[n, terminal] - desired) ** 2, 1))))
    dev_dare = np.abs(poses[10, "dare"] - poses[25, "weight"]).max()
    dev_weight = np.abs(poses[10, "weight"] - poses[25, "weight"]).max()
    assert dev_dare <= 0.01
    assert dev_dare <= 0.35 * dev_weight
    assert rms[10, "dare"] == pytest.approx(rms[25, "weight"], rel=0.05)
