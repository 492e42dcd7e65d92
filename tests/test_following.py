"""Following a leading partner (issue 19): the passivity controller and the phase follower."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.following import PassivityController, PhaseFollower

DT = 0.02
finite = st.floats(min_value=-200.0, max_value=200.0, allow_nan=False)
speed = st.floats(min_value=-1.0, max_value=1.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    reserve=st.floats(min_value=0.0, max_value=5.0),
    ticks=st.lists(st.tuples(finite, finite, finite, speed, speed, speed), min_size=1, max_size=80),
)
def test_port_energy_never_below_the_reserve(reserve, ticks):
    """Any forces and commands: the observed energy stays >= -E0 (1e-9 J), and the added velocity
    is along the force and never larger than the command's component against it."""
    pc = PassivityController(reserve)
    arm2 = pc.torque_arm_m**2
    energy = 0.0
    for fx, fy, tz, vx, vy, om in ticks:
        f, v = np.array([fx, fy, tz]), np.array([vx, vy, om])
        out = pc.step(f, v, DT)
        energy += float(f @ out.cmd_world) * DT
        assert out.energy_j == pytest.approx(energy, abs=1e-9)
        assert out.energy_j >= -reserve - 1e-9
        added = out.cmd_world - v
        weighted = np.array([fx, fy, tz / arm2])
        if out.added_admittance == 0.0:
            assert np.all(added == 0.0)
        else:
            np.testing.assert_allclose(added, out.added_admittance * weighted, atol=1e-12)
            opposing = max(0.0, -float(f @ v))
            gain = fx**2 + fy**2 + tz**2 / arm2
            assert out.added_admittance * gain <= opposing + 1e-9


def test_passive_commands_pass_unchanged():
    """A command along the force (the person leads, the robot follows) is never modified."""
    pc = PassivityController(0.0)
    for k in range(100):
        f = np.array([30.0 * math.cos(0.05 * k), 30.0 * math.sin(0.05 * k), 1.0])
        v = 0.01 * f
        out = pc.step(f, v, DT)
        assert np.array_equal(out.cmd_world, v)
    assert pc.energy_j > 0.0


def test_reserve_spent_then_projected():
    """Moving against a constant 10 N pull: 1 J of reserve lasts 1 J / (10 N * 0.5 m/s) = 0.2 s;
    afterwards the command's component against the force is removed (the robot stops)."""
    pc = PassivityController(1.0)
    f, v = np.array([-10.0, 0.0, 0.0]), np.array([0.5, 0.1, 0.0])
    outs = [pc.step(f, v, DT) for _ in range(20)]
    assert [o.added_admittance == 0.0 for o in outs[:10]] == [True] * 10
    for o in outs[11:]:
        np.testing.assert_allclose(o.cmd_world, [0.0, 0.1, 0.0], atol=1e-12)
    assert pc.energy_j == pytest.approx(-1.0, abs=1e-12)


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="reserve_j"):
        PassivityController(-1.0)
    with pytest.raises(ValueError, match="torque_arm_m"):
        PassivityController(1.0, torque_arm_m=0.0)
    with pytest.raises(ValueError, match="rate_max"):
        PhaseFollower(rate_max=1.0)


def test_non_finite_force_passes_the_command_uncounted():
    pc = PassivityController(0.0)
    out = pc.step(np.array([np.nan, 0.0, 0.0]), np.array([0.3, 0.0, 0.0]), DT)
    assert out.cmd_world[0] == 0.3 and pc.energy_j == 0.0


@settings(max_examples=60, deadline=None)
@given(
    forces=st.lists(st.floats(min_value=-100.0, max_value=100.0), min_size=1, max_size=200),
    rate_max=st.floats(min_value=0.0, max_value=0.9),
    lead_max=st.floats(min_value=0.0, max_value=2.0),
)
def test_phase_rate_and_lead_are_bounded(forces, rate_max, lead_max):
    """Any forces along the path: 1 - r_max <= ds/dt <= 1 + r_max (or the lead bound binds) and
    |s - t| <= lead_max always; the phase never runs backwards."""
    ph = PhaseFollower(rate_max=rate_max, lead_max_s=lead_max)
    s_prev = 0.0
    for k, fa in enumerate(forces):
        t = k * DT
        s = ph.step(t, np.array([fa, 0.0]), np.array([0.3, 0.0]), DT, active=True)
        assert abs(s - (t + DT)) <= lead_max + 1e-12
        assert s >= s_prev - 1e-12
        assert s - s_prev <= (1.0 + rate_max) * DT + 1e-12
        s_prev = s


def test_phase_leads_with_a_pull_along_the_path_and_returns_when_released():
    """A partner pulling 15 N along the path for 1 s: the phase gains 0.3 s (r_max 0.3); released,
    it returns to the music within 1 s and stays there."""
    ph = PhaseFollower(rate_max=0.3, lead_force_n=15.0, lead_max_s=1.0)
    v = np.array([0.0, 0.4])  # travelling +y
    t = 0.0
    for _ in range(50):
        ph.step(t, np.array([0.0, 15.0]), v, DT, active=True)
        t += DT
    assert ph.phase_s - t == pytest.approx(0.3, abs=1e-9)
    for _ in range(50):
        ph.step(t, np.zeros(2), v, DT, active=False)
        t += DT
    assert ph.phase_s == pytest.approx(t, abs=1e-12)


def test_phase_is_rotation_invariant():
    """Rotating the force and the reference velocity together leaves the phase unchanged."""
    rng = np.random.default_rng(2)
    fs, vs = rng.normal(0, 20, (100, 2)), rng.normal(0, 0.3, (100, 2))
    c, s = math.cos(1.1), math.sin(1.1)
    rot = np.array([[c, -s], [s, c]])
    a, b = PhaseFollower(), PhaseFollower()
    for k in range(100):
        pa = a.step(k * DT, fs[k], vs[k], DT, True)
        pb = b.step(k * DT, rot @ fs[k], rot @ vs[k], DT, True)
        assert pa == pytest.approx(pb, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    fx=finite,
    fy=finite,
    vx=speed,
    vy=speed,
    threshold=st.floats(min_value=1.0, max_value=100.0),
)
def test_compliant_stop_yields_along_the_force_within_bounds(fx, fy, vx, vy, threshold):
    """A stopped robot's command changes at most accel*dt per tick, never exceeds the speed cap
    once settled, and settles along the force (or at rest below the threshold)."""
    from dancempc.following import compliant_stop

    f = np.array([fx, fy, 0.0])
    cmd = np.array([vx, vy, 0.0])
    for _ in range(200):
        new = compliant_stop(f, cmd, DT, threshold, 200.0, 0.25, 0.8)
        assert np.linalg.norm(new[:2] - cmd[:2]) <= 0.8 * DT + 1e-12
        cmd = new
    mag = math.hypot(fx, fy)
    assert np.linalg.norm(cmd[:2]) <= 0.25 + 1e-9
    if mag <= threshold:
        np.testing.assert_allclose(cmd[:2], 0.0, atol=1e-12)
    else:
        expected = min((mag - threshold) / 200.0, 0.25) * np.array([fx, fy]) / mag
        np.testing.assert_allclose(cmd[:2], expected, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    reserve=st.floats(min_value=0.0, max_value=5.0),
    ticks=st.lists(st.tuples(finite, finite, finite, speed, speed, speed), min_size=1, max_size=80),
)
def test_split_ports_each_keep_half_the_reserve(reserve, ticks):
    """Split ports: the planar energy (F . v) and the twist energy (tau omega) each stay >= -E0/2
    (1e-9 J) for any forces and commands; the planar correction is along the planar force, the
    twist correction along the torque."""
    pc = PassivityController(reserve, split=True)
    planar = twist = 0.0
    for fx, fy, tz, vx, vy, om in ticks:
        f, v = np.array([fx, fy, tz]), np.array([vx, vy, om])
        out = pc.step(f, v, DT)
        planar += (fx * out.cmd_world[0] + fy * out.cmd_world[1]) * DT
        twist += tz * out.cmd_world[2] * DT
        assert pc.channel_energies_j == pytest.approx((planar, twist), abs=1e-9)
        assert planar >= -reserve / 2 - 1e-9 and twist >= -reserve / 2 - 1e-9
        added = out.cmd_world - v
        # planar change parallel to the planar force
        assert abs(added[0] * fy - added[1] * fx) <= 1e-9 * (1.0 + abs(fx) + abs(fy))
        if tz == 0.0:
            assert added[2] == 0.0


def test_split_ports_an_estimated_torque_cannot_pay_for_the_planar_port():
    """A (spurious) torque along the yaw rate brings in energy; joint ports let it pay for moving
    against the planar force, split ports do not."""
    f, v = np.array([-10.0, 0.0, 4.0]), np.array([0.3, 0.0, 1.0])
    joint, split = PassivityController(0.5), PassivityController(0.5, split=True)
    for _ in range(50):
        j, s = joint.step(f, v, DT), split.step(f, v, DT)
    assert j.cmd_world[0] == pytest.approx(0.3)  # 4 W in by the torque, 3 W out: passive
    assert s.cmd_world[0] == pytest.approx(0.0, abs=1e-12)  # the planar port is spent
    assert split.channel_energies_j[0] == pytest.approx(-0.25)
