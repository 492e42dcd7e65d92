"""The MPC's interaction-force objective (issue 19): the partner's predicted hand as a cost term.

``w_f |p - p*|^2 + (W - w_f) |p - r|^2`` is written as ``W |p - b|^2`` with
``b = r + (w_f / W) (p* - r)`` (constant Hessian): the identity, its effect on the plan and that
it is inert where it should be are checked here.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_mpc import Line

from dancempc.config import DriveConfig, MpcConfig, SolverConfig
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.mpc import MpcCorrector
from dancempc.robot.drive import Drive

DT = 0.02
DRIVE = Drive(DriveConfig())
coord = st.floats(min_value=-5.0, max_value=5.0)


@settings(max_examples=100, deadline=None)
@given(
    p=st.tuples(coord, coord), r=st.tuples(coord, coord), q=st.tuples(coord, coord),
    p2=st.tuples(coord, coord), total=st.floats(min_value=1.0, max_value=1000.0),
    frac=st.floats(min_value=0.0, max_value=1.0),
)  # fmt: skip
def test_blended_reference_is_the_sum_of_both_terms(p, r, q, p2, total, frac):
    """For any positions, ``w_f |p - p*|^2 + (W - w_f) |p - r|^2 - W |p - b|^2`` is the same
    for every ``p`` (1e-9 relative): the blend is the two-term cost up to a constant."""
    p, r, q, p2 = map(np.array, (p, r, q, p2))
    w_f = frac * total
    b = r + (w_f / total) * (q - r)

    def gap(x):
        return (
            w_f * np.sum((x - q) ** 2)
            + (total - w_f) * np.sum((x - r) ** 2)
            - total * np.sum((x - b) ** 2)
        )

    assert gap(p) == pytest.approx(gap(p2), rel=1e-9, abs=1e-9 * total * 100.0)


def _step(c, t=0.0):
    return c.step(
        CorrectorInput(
            t_s=t, pose=np.zeros(3), velocity=np.zeros(3), q_human=np.zeros(3),
            human_active=np.zeros(3, dtype=bool),
        )
    )  # fmt: skip


def _corrector(**mpc):
    solver = SolverConfig(backend="osqp", time_budget_s=10.0)
    c = MpcCorrector(MpcConfig(**mpc), solver, Line(0.3), DRIVE, DT)
    c.reset(np.zeros(3))
    return c


def test_without_weight_the_partner_changes_nothing():
    """w_force 0: set_partner has no effect on the command (bit for bit)."""
    a, b = _corrector(), _corrector()
    b.set_partner(np.array([0.0, 0.3]), np.array([0.0, 0.5]), 500.0)
    for k in range(5):
        np.testing.assert_array_equal(_step(a, t=k * DT).cmd, _step(b, t=k * DT).cmd)


def test_partner_to_the_left_pulls_the_plan_left_by_its_share():
    """A partner 0.2 m to the left (at rest): the plan's stage positions move toward them by
    the share w_f / W of the gap (w_f = w_force K^2 capped), more for a stiffer hold; cleared,
    the plan tracks the reference."""
    shares = []
    for k in (50.0, 200.0, 2000.0):
        c = _corrector(w_force=0.005, w_force_position_max=400.0)
        c.set_partner(np.array([0.0, 0.2]), np.zeros(2), k)
        _step(c)
        w_f = min(0.005 * k * k, 400.0)
        share = w_f / (40.0 + 400.0)
        ref_y = c.last_params.pose_ref[:, 1]
        np.testing.assert_allclose(ref_y, share * 0.2, atol=1e-12)
        shares.append(float(c.last_plan.states[-1, 1]))
    assert shares[0] < shares[1] < shares[2] and shares[0] > 0.0
    c = _corrector(w_force=0.005)
    c.set_partner(None)
    _step(c)
    np.testing.assert_allclose(c.last_params.pose_ref[:, 1], 0.0, atol=1e-12)


def test_partner_velocity_is_previewed():
    """A partner moving forward at 0.5 m/s from the robot's position: stage k's target is
    ``0.5 k dt`` ahead (blended by the share), the reference's own motion added."""
    c = _corrector(w_force=1.0, w_force_position_max=400.0)
    c.set_partner(np.zeros(2), np.array([0.5, 0.0]), 100.0)
    _step(c)
    stages = DT * np.arange(1, c.qp.N + 1)
    share = 400.0 / 440.0
    expected = 0.3 * stages + share * (0.5 * stages - 0.3 * stages)
    np.testing.assert_allclose(c.last_params.pose_ref[:, 0], expected, atol=1e-12)


def test_paper_feedback_has_no_force_objective():
    cfg = MpcConfig(w_force=0.01)
    solver = SolverConfig(backend="osqp", time_budget_s=10.0)
    c = MpcCorrector(cfg, solver, Line(0.3), DRIVE, DT, offset_model="paper")
    assert c.config.w_force == 0.0


def test_non_finite_partner_is_cleared():
    c = _corrector(w_force=0.01)
    c.set_partner(np.array([np.nan, 0.0]), np.zeros(2), 100.0)
    _step(c)
    np.testing.assert_allclose(c.last_params.pose_ref[:, 1], 0.0, atol=1e-12)


def test_a_partner_without_torque_does_not_turn_the_dancer():
    """partners/default (a TUNE scenario), MPC: the partner's hand carries no torque, so the
    base should keep the routine's heading: RMS heading error below 0.1 rad (0.048 measured).
    It was 0.33 rad (19 deg) until session 12, for two reasons: the force objective makes the
    QP's position weight 13.5x the default (540 : 10 against 40 : 10) and a turned omni base is
    faster along some directions, so the MPC turned the base 0.34 rad in the first second; and
    the twist port's robust bound (0.75 N m) paid for every radian turned without a torque, so
    after 1/3 rad the heading could never come back. The scenarios now keep the default's
    heading-to-position ratio (``w_heading`` 135) and count the twist port at the torque
    estimate (``torque_uncertainty_nm`` 0); with ``hand_source: figure`` this costs no lag
    (`default` 0.109 s either way; scaling ``w_heading`` with the Kalman hand: 0.132 s)."""
    from dancempc import simulate
    from tests.conftest import experiment

    config = experiment(
        "partners/default", **{"corrector.mode": "mpc", "solver.time_budget_s": 10.0}
    )
    run = simulate.run(config)
    assert np.max(np.abs(run["human_torque_z_nm"])) == 0.0
    error = np.angle(np.exp(1j * (run["theta_rad"] - run["theta_ref_rad"])))
    assert np.sqrt(np.mean(error**2)) < 0.1


def test_the_partner_scenarios_keep_the_defaults_heading_to_position_ratio():
    """Every scenario with the force objective (``w_force`` > 0) carries ``w_position +
    w_force_position_max`` on the QP's position error; its ``w_heading`` is the default's times
    the same factor (one source: the defaults), so the heading keeps the weight it has against
    the position without a partner."""
    from dancempc import config as cfg
    from tests.conftest import REPO

    default = MpcConfig()
    files = sorted((REPO / "experiments" / "partners").glob("*.yaml"))
    files += [REPO / "experiments" / "leading_partner.yaml"]
    files += sorted((REPO / "benchmarks" / "partners_tune").glob("*.yaml"))
    assert len(files) == 11
    for path in files:
        mpc = cfg.load(path).corrector.mpc
        assert mpc.w_force > 0.0, path
        factor = (mpc.w_position + mpc.w_force_position_max) / mpc.w_position
        assert math.isclose(mpc.w_heading, default.w_heading * factor, rel_tol=1e-12), path
