"""Following a leading partner (issue 19): the passivity controller and the phase follower."""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from dancempc.following import (
    BrakingStiffness,
    PassivityController,
    PhaseFollower,
    StartupGuard,
)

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


# ------------------------------------------------------------------ robust, measured-flow port
@settings(max_examples=80, deadline=None)
@given(
    stiffness=st.floats(min_value=30.0, max_value=2000.0),
    damping=st.floats(min_value=2.0, max_value=80.0),
    lead_s=st.floats(min_value=-0.6, max_value=0.6),
    scale=st.floats(min_value=0.7, max_value=1.3),
    resistance=st.floats(min_value=0.0, max_value=6.0),
    uncertainty=st.floats(min_value=0.5, max_value=6.0),
    admittance=st.floats(min_value=0.0, max_value=0.01),
    reserve=st.floats(min_value=0.0, max_value=2.0),
    seed=st.integers(0, 2**16),
)
def test_robust_port_is_passive_for_any_partner(
    stiffness, damping, lead_s, scale, resistance, uncertainty, admittance, reserve, seed
):
    """The person's *true* energy stays >= -E0 (1e-9 J) for any partner the estimate is within dF
    of: a partner of random stiffness and damping who leads (or lags) a scaled circle and resists
    with up to 6 N, a robot that dances the music's circle plus an admittance on the estimated
    force, an estimate off by up to dF in a random direction every tick (the dead-band, noise,
    lag), the base doing what it is told (measured flow = command)."""
    rng = np.random.default_rng(seed)
    pc = PassivityController(reserve, force_uncertainty_n=uncertainty)
    omega = 2.0 * math.pi / 5.0  # one circle of radius 0.5 m in 5 s

    def circle(t, s):
        return s * 0.5 * np.array([math.sin(omega * t), 1.0 - math.cos(omega * t)])

    def circle_v(t, s):
        return s * 0.5 * omega * np.array([math.cos(omega * t), math.sin(omega * t)])

    p, true_energy = np.zeros(2), 0.0
    v_prev = np.zeros(2)
    for k in range(250):
        t = k * DT
        hand, hand_v = circle(t + lead_s, scale), circle_v(t + lead_s, scale)
        f_true = stiffness * (hand - p) + damping * (hand_v - v_prev)
        if np.linalg.norm(v_prev) > 0.0:  # a resistance against the robot's motion
            f_true = f_true - resistance * v_prev / np.linalg.norm(v_prev)
        error = rng.normal(size=2)
        f_est = f_true + uncertainty * rng.uniform() * error / np.linalg.norm(error)
        f3 = np.array([f_est[0], f_est[1], 0.0])
        cmd = np.array([*(circle_v(t, 1.0) + admittance * f_est), 0.0])
        out = pc.limit(f3, cmd, DT)
        v = out.cmd_world[:2]
        energy = pc.observe(f3, out.cmd_world, DT)
        true_energy += float(f_true @ v) * DT
        assert true_energy >= energy - 1e-9  # the observer's energy is a lower bound
        assert energy >= -0.5 * reserve - 1e-9  # the planar port's floor holds
        p, v_prev = p + v * DT, v
    assert true_energy >= -reserve - 1e-9


def _turn_alone(pc: PassivityController, ticks: int, omega: float = 1.0) -> np.ndarray:
    """The twist commands :meth:`PassivityController.limit` lets through for a robot that turns
    at ``omega`` [rad/s] on its own (no force, no torque), the base doing what it is told."""
    out = []
    for _ in range(ticks):
        cmd = pc.limit(np.zeros(3), np.array([0.0, 0.0, omega]), DT).cmd_world
        pc.observe(np.zeros(3), cmd, DT)
        out.append(cmd[2])
    return np.array(out)


def test_the_twist_port_pays_for_every_radian_turned_alone_unless_told_its_torque_error():
    """With the torque error bound ``dF x arm`` (0.75 N m) and no torque the twist port's reserve
    (E0 / 2 = 0.25 J) buys ``0.25 / 0.75`` = 1/3 rad of turning, then every yaw command is
    zeroed for the rest of the run (found by helper H19: ``leading_partner`` stayed 0.34 rad off
    its heading, a routine with turns 0.44-0.52 rad RMS); with ``torque_uncertainty_nm`` 0 the
    robot turns freely, and any bound gives ``E0 / (2 dtau)`` rad (1e-9)."""
    default = _turn_alone(PassivityController(0.5, force_uncertainty_n=3.0), 200)
    turned = float(np.sum(default) * DT)
    assert turned == pytest.approx(0.25 / 0.75, abs=1e-9)
    assert np.all(default[-100:] == 0.0)
    free = _turn_alone(
        PassivityController(0.5, force_uncertainty_n=3.0, torque_uncertainty_nm=0.0), 2000
    )
    assert np.all(free == 1.0)
    small = _turn_alone(
        PassivityController(0.5, force_uncertainty_n=3.0, torque_uncertainty_nm=0.05), 400
    )
    assert float(np.sum(small) * DT) == pytest.approx(0.25 / 0.05, abs=1e-9)
    with pytest.raises(ValueError, match="torque_uncertainty_nm"):
        PassivityController(0.5, torque_uncertainty_nm=-1.0)
    with pytest.raises(ValueError, match="torque_uncertainty_nm"):
        PassivityController(0.5, torque_uncertainty_nm=math.inf)


@settings(max_examples=60, deadline=None)
@given(
    reserve=st.floats(min_value=0.0, max_value=2.0),
    d_tau=st.floats(min_value=0.0, max_value=2.0),
    ticks=st.lists(
        st.tuples(
            st.floats(-20.0, 20.0),  # the torque estimate [N m]
            st.floats(-1.0, 1.0),  # the true torque's offset from it, x d_tau
            st.floats(-2.0, 2.0),  # the commanded yaw rate [rad/s]
        ),
        min_size=1,
        max_size=120,
    ),
)
def test_the_twist_port_is_passive_for_any_torque_within_its_bound(reserve, d_tau, ticks):
    """Any torque estimates, true torques within ``torque_uncertainty_nm`` of them and yaw
    commands: the twist port's observed energy is a lower bound of the true ``int tau omega
    dt``, which stays >= -E0 / 2 (1e-9 J), the base doing what it is told."""
    pc = PassivityController(reserve, force_uncertainty_n=3.0, torque_uncertainty_nm=d_tau)
    true_energy = 0.0
    for tau_est, off, omega in ticks:
        f = np.array([0.0, 0.0, tau_est])
        cmd = pc.limit(f, np.array([0.0, 0.0, omega]), DT).cmd_world
        pc.observe(f, cmd, DT)
        true_energy += (tau_est + off * d_tau) * cmd[2] * DT
        twist = pc.channel_energies_j[1]
        scale = 1e-9 * (1.0 + abs(tau_est))
        assert true_energy >= twist - scale * len(ticks)
        assert twist >= -reserve / 2 - scale
    assert true_energy >= -reserve / 2 - 1e-9 * len(ticks) * 21.0


@settings(max_examples=60, deadline=None)
@given(
    reserve=st.floats(min_value=0.0, max_value=5.0),
    uncertainty=st.floats(min_value=0.0, max_value=10.0),
    ticks=st.lists(st.tuples(finite, finite, finite, speed, speed, speed), min_size=1, max_size=80),
)
def test_robust_limit_keeps_each_port_above_its_floor(reserve, uncertainty, ticks):
    """Any estimated forces and commands: after limit() and observe() of the limited command, the
    planar and the twist lower-bound energies each stay >= -E0 / 2 (1e-9 J); a limited planar
    command is the command scaled down or the command plus a velocity along the force."""
    pc = PassivityController(reserve, force_uncertainty_n=uncertainty)
    for fx, fy, tz, vx, vy, om in ticks:
        f, v = np.array([fx, fy, tz]), np.array([vx, vy, om])
        out = pc.limit(f, v, DT)
        pc.observe(f, out.cmd_world, DT)
        planar, twist = pc.channel_energies_j
        scale = 1e-9 * (1.0 + abs(fx) + abs(fy) + abs(tz))
        assert planar >= -reserve / 2 - scale and twist >= -reserve / 2 - scale
        added = out.cmd_world[:2] - v[:2]
        along = abs(added[0] * fy - added[1] * fx) <= 1e-9 * (1.0 + abs(fx) + abs(fy))
        scaled = (
            abs(out.cmd_world[0] * vy - out.cmd_world[1] * vx) <= 1e-12
            and float(out.cmd_world[:2] @ v[:2]) >= -1e-15
        )
        assert along or scaled


def test_robust_port_stands_still_once_a_hidden_resistance_spent_the_reserve():
    """A force inside the uncertainty (2 N < dF = 3 N) against the motion: moving costs
    (2 + 3) N |v|, the planar half of 1 J lasts 0.5 J / (5 N * 0.5 m/s) = 0.2 s (10 ticks and a
    scaled-down eleventh), then the robot stands still."""
    pc = PassivityController(1.0, force_uncertainty_n=3.0)
    f, v = np.array([-2.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0])
    speeds = []
    for _ in range(40):
        out = pc.limit(f, v, DT)
        pc.observe(f, out.cmd_world, DT)
        speeds.append(out.cmd_world[0])
    moving = sum(1 for s in speeds if s > 0.0)
    assert moving == 11 and 0.0 < speeds[10] < 0.5
    assert speeds[-1] == 0.0
    assert pc.channel_energies_j[0] == pytest.approx(-0.5)


def test_robust_port_measured_flow_counts_what_the_base_did():
    """The supervisor let the base run on against the force: observe() counts it (the command
    the limit passed is not what is counted), and the next command yields along the force."""
    pc = PassivityController(0.5, force_uncertainty_n=1.0)
    f = np.array([-20.0, 0.0, 0.0])
    pc.observe(f, np.array([0.5, 0.0, 0.0]), DT)  # -0.21 J: the floor -0.25 J is near
    pc.observe(f, np.array([0.5, 0.0, 0.0]), DT)  # -0.42 J: below it
    assert pc.channel_energies_j[0] == pytest.approx(-0.42)
    out = pc.limit(f, np.array([0.0, 0.0, 0.0]), DT)
    assert out.cmd_world[0] < 0.0 and out.cmd_world[1] == 0.0  # along the force, toward -x


@settings(max_examples=100, deadline=None)
@given(fx=finite, fy=finite, vx=speed, vy=speed, onset=st.floats(0.0, 100.0))
def test_yield_to_force_moves_along_a_large_force(fx, fy, vx, vy, onset):
    """Above the onset the command's speed along the force is >= the ramp (reaching 0.15 m/s at
    the limit); the change is along the force (the power only grows) and at most the ramp's
    speed plus the command's speed against the force; below the onset nothing changes."""
    from dancempc.following import yield_to_force

    limit, speed_min = onset + 12.0, 0.15
    f, v = np.array([fx, fy, 0.0]), np.array([vx, vy, 0.3])
    out = yield_to_force(f, v, onset, limit, speed_min)
    mag = math.hypot(fx, fy)
    assert out[2] == v[2]
    if mag <= onset:
        assert np.array_equal(out, v)
        return
    need = speed_min * min(1.0, (mag - onset) / (limit - onset))
    unit = f[:2] / mag
    assert float(unit @ out[:2]) >= need - 1e-12
    added = out[:2] - v[:2]
    assert float(f[:2] @ added) >= -1e-12
    assert abs(added[0] * fy - added[1] * fx) <= 1e-9 * (1.0 + mag)
    assert float(np.linalg.norm(added)) <= need + max(0.0, -float(unit @ v[:2])) + 1e-12


def test_yield_to_force_bad_parameters_raise():
    from dancempc.following import yield_to_force

    with pytest.raises(ValueError, match="onset_n"):
        yield_to_force(np.zeros(3), np.zeros(3), 100.0, 50.0, 0.1)
    with pytest.raises(ValueError, match="speed_mps"):
        yield_to_force(np.zeros(3), np.zeros(3), 10.0, 50.0, -0.1)
    with pytest.raises(ValueError, match="force_uncertainty_n"):
        PassivityController(1.0, force_uncertainty_n=-1.0)
    with pytest.raises(ValueError, match="brake_force_max_n"):
        PassivityController(1.0, brake_force_max_n=0.0)


@settings(max_examples=80, deadline=None)
@given(
    speed0=st.floats(min_value=0.0, max_value=1.0),
    along=st.floats(min_value=-60.0, max_value=60.0),
    stiffness=st.floats(min_value=0.0, max_value=2000.0),
    decel=st.floats(min_value=0.5, max_value=3.0),
    lag=st.floats(min_value=0.0, max_value=0.1),
    damping=st.one_of(st.just(0.0), st.floats(min_value=0.0, max_value=1000.0)),
)
def test_braking_energy_bounds_the_work_against_a_partner_who_stops_dead(
    speed0, along, stiffness, decel, lag, damping
):
    """A robot at ``speed0`` brakes (after ``lag``, at ``decel``) while the partner's hand stops
    dead: their force starts at ``along`` along the motion and drops by ``K x`` and by their
    damping's ``D v`` against the robot's velocity. The work it does against them (integrated
    at 0.1 ms, 1e-3 J + 1 % tolerance) is at most braking_energy_j, for a true force within dF
    of the estimate; without the damping term it is not (for a damping that matters)."""
    pc = PassivityController(1.0, force_uncertainty_n=2.0, brake_decel_mps2=decel, brake_lag_s=lag)
    true_along = along - 2.0  # the worst true force within dF of the estimate
    f, u = np.array([along, 0.0, 0.0]), np.array([speed0, 0.0, 0.0])
    bound = pc.braking_energy_j(f, u, stiffness, damping)
    h, x, v, t, work = 1e-4, 0.0, speed0, 0.0, 0.0
    while v > 0.0:
        force = true_along - stiffness * x - damping * v  # > 0: along the motion
        work += max(0.0, -force) * v * h
        x += v * h
        t += h
        if t >= lag:
            v -= decel * h
    assert work <= bound * 1.01 + 1e-3
    # the damping term is the work of D v alone: D (s^2 lag + s^3 / (3 a))
    extra = bound - pc.braking_energy_j(f, u, stiffness)
    assert extra == pytest.approx(
        damping * speed0**2 * (lag + speed0 / (3.0 * decel)), rel=1e-12, abs=1e-12
    )


def test_braking_energy_without_the_damping_term_misses_the_damper():
    """A partner of 500 N s/m and no stiffness, in time with the robot (no force now), whose hand
    stops dead while the robot is at 0.5 m/s: the damper takes 500 x 0.5^2 x (0.05 + 0.5 / 3)
    = 27.1 J against the braking robot; the bound without the damping term says 2 N x d."""
    pc = PassivityController(1.0, force_uncertainty_n=2.0, brake_decel_mps2=1.0, brake_lag_s=0.05)
    f, u = np.zeros(3), np.array([0.5, 0.0, 0.0])
    d = 0.5 * 0.05 + 0.25 / 2.0
    assert pc.braking_energy_j(f, u, 0.0) == pytest.approx(2.0 * d, rel=1e-12)
    with_d = pc.braking_energy_j(f, u, 0.0, 500.0)
    assert with_d == pytest.approx(2.0 * d + 500.0 * 0.25 * (0.05 + 0.5 / 3.0), rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    reserve=st.floats(min_value=0.0, max_value=5.0),
    stiffness=st.floats(min_value=0.0, max_value=2000.0),
    damping=st.one_of(st.just(0.0), st.floats(min_value=0.0, max_value=1000.0)),
    ticks=st.lists(st.tuples(finite, finite, finite, speed, speed, speed), min_size=1, max_size=60),
)
def test_braking_reserve_is_kept_in_the_tank(reserve, stiffness, damping, ticks):
    """With a deceleration bound, every limited command leaves the planar port able to brake:
    E + g(v) dt - B(v) >= floor (1e-6 J) whenever the port was at or above its floor (B with
    the stiffness and the damping)."""
    pc = PassivityController(
        reserve, force_uncertainty_n=3.0, storage_max_j=1.0, brake_decel_mps2=1.0, brake_lag_s=0.05
    )
    for fx, fy, tz, vx, vy, om in ticks:
        f, v = np.array([fx, fy, tz]), np.array([vx, vy, om])
        before = pc.channel_energies_j[0]
        out = pc.limit(f, v, DT, stiffness, damping)
        u = out.cmd_world
        g = fx * u[0] + fy * u[1] - 3.0 * math.hypot(u[0], u[1])
        if before >= -reserve / 2:
            brake = pc.braking_energy_j(f, u, stiffness, damping)
            slack = before + g * DT - brake + reserve / 2
            assert slack >= -1e-6
        pc.observe(f, u, DT)


# ------------------------------------------------------------------ online force-error bound
vec2 = st.tuples(finite, finite).map(np.array)


@settings(max_examples=60, deadline=None)
@given(
    pairs=st.lists(st.tuples(vec2, vec2), min_size=1, max_size=60),
    delay=st.integers(1, 8),
    window=st.integers(1, 30),
    gain=st.floats(0.5, 3.0),
    floor=st.floats(0.0, 10.0),
    angle=st.floats(-math.pi, math.pi),
)
def test_force_error_bound_is_the_window_peak_of_the_realised_residuals(
    pairs, delay, window, gain, floor, angle
):
    """The bound of tick k is max(floor, gain * max |m_j - p_(j - delay)|) over the residuals
    realised in the last ``window`` ticks (an independent brute-force evaluation, 1e-9 N), never
    below the floor, and the same after a rotation of the world (both forces rotated)."""
    from dancempc.following import ForceErrorBound

    bound = ForceErrorBound(delay * DT, DT, window * DT, gain, floor)
    turned = ForceErrorBound(delay * DT, DT, window * DT, gain, floor)
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    residual = {}
    for k, (measured, predicted) in enumerate(pairs):
        got = bound.step(measured, predicted)
        got_turned = turned.step(rot @ measured, rot @ predicted)
        if k >= delay:
            residual[k] = float(np.linalg.norm(measured - pairs[k - delay][1]))
        recent = [r for j, r in residual.items() if j > k - window]
        expected = max(floor, gain * max(recent, default=0.0))
        assert got == pytest.approx(expected, abs=1e-9) and got >= floor
        assert got_turned == pytest.approx(got, rel=1e-9, abs=1e-9)


def test_force_error_bound_skips_missing_predictions_and_decays_to_the_floor():
    """No prediction yet (None) or a non-finite one: no residual; a 12 N error seen once raises
    the bound to 12 N (gain 1) for exactly the window, then it is back at the floor."""
    from dancempc.following import ForceErrorBound

    bound = ForceErrorBound(0.06, DT, 0.2, 1.0, 3.0)  # delay 3 ticks, window 10 ticks
    zero = np.zeros(2)
    assert bound.step(zero, None) == 3.0
    assert bound.step(zero, np.array([np.nan, 0.0])) == 3.0
    assert bound.step(zero, np.array([12.0, 0.0])) == 3.0  # realised 3 ticks later
    values = [bound.step(zero, zero) for _ in range(15)]
    # ticks 3..14: residuals of ticks 0 (None), 1 (nan), 2 (12 N), then zeros
    assert values[:2] == [3.0, 3.0]  # ticks 3, 4: the prediction of tick 0/1 was missing
    assert values[2:12] == [12.0] * 10  # tick 5 realises the 12 N error; 10 ticks of window
    assert values[12:] == [3.0] * 3
    with pytest.raises(ValueError, match="window_s"):
        ForceErrorBound(0.1, DT, 0.0, 1.0, 3.0)
    with pytest.raises(ValueError, match="gain"):
        ForceErrorBound(0.1, DT, 0.5, 0.0, 3.0)


@settings(max_examples=60, deadline=None)
@given(
    reserve=st.floats(min_value=0.0, max_value=5.0),
    ticks=st.lists(
        st.tuples(finite, finite, speed, speed, st.floats(0.0, 60.0)), min_size=1, max_size=60
    ),
)
def test_limit_with_a_larger_error_bound_only_yields_along_a_clear_force(reserve, ticks):
    """For any per-tick bound dF_t (set_force_error) the planar lower-bound energy at dF_t stays
    >= -E0 / 2 for the limited command (1e-9 J), and the limit adds a velocity along the force
    only where the force is clear of it (|F| >= 2 dF_t); elsewhere it only scales the command
    down. A bound below force_uncertainty_n means force_uncertainty_n."""
    pc = PassivityController(reserve, force_uncertainty_n=3.0, yield_max_mps=0.5)
    for fx, fy, vx, vy, bound in ticks:
        pc.set_force_error(bound)
        d_f = max(bound, 3.0)
        f, v = np.array([fx, fy, 0.0]), np.array([vx, vy, 0.0])
        before = pc.channel_energies_j[0]
        out = pc.limit(f, v, DT)
        u = out.cmd_world[:2]
        lower = before + (fx * u[0] + fy * u[1] - d_f * math.hypot(*u)) * DT
        if before >= -reserve / 2:
            assert lower >= -reserve / 2 - 1e-9 * (1.0 + abs(fx) + abs(fy))
        if math.hypot(fx, fy) < 2.0 * d_f:
            cross = abs(u[0] * vy - u[1] * vx)
            assert cross <= 1e-12 and float(u @ v[:2]) >= -1e-15  # scaled down only
            assert math.hypot(*u) <= math.hypot(vx, vy) + 1e-12
        pc.observe(f, out.cmd_world, DT)


# ------------------------------------------------------------------ braking stiffness (issue 19)
def _circle(t, s, omega):
    return s * 0.5 * np.array([math.sin(omega * t), 1.0 - math.cos(omega * t)])


def _circle_v(t, s, omega):
    return s * 0.5 * omega * np.array([math.cos(omega * t), math.sin(omega * t)])


def _damped_partner_stops_dead(
    stiffness, damping, lead_s, scale, stop_s, admittance, collapse, seed, damping_term=True
):
    """The person's lowest true energy [J] and the bound it must keep (see the next test)."""
    rng = np.random.default_rng(seed)
    reserve, d_f, decel, lag = 0.5, 3.0, 1.0, DT
    pc = PassivityController(
        reserve,
        force_uncertainty_n=d_f,
        storage_max_j=1.0,
        brake_decel_mps2=decel,
        brake_lag_s=lag,
    )
    k_est, d_est = collapse * stiffness, collapse * damping
    bound = BrakingStiffness(0.0, 1.0, 1.0, DT)  # K + 1 sigma, sigma = |K_true - K_est|
    bound_d = BrakingStiffness(0.0, 1.0, 1.0, DT)  # D + 1 sigma, sigma = |D_true - D_est|
    omega = 2.0 * math.pi / 5.0
    p, v, cmd_prev, true_energy, lowest = np.zeros(2), np.zeros(2), np.zeros(2), 0.0, 0.0
    for k in range(300):
        t = k * DT
        th = min(t, stop_s)  # the hand stops dead at stop_s
        hand = _circle(th + lead_s, scale, omega) - _circle(lead_s, scale, omega)
        hand_v = _circle_v(th + lead_s, scale, omega) if t < stop_s else np.zeros(2)
        f_true = stiffness * (hand - p) + damping * (hand_v - v)
        error = rng.normal(size=2)
        f_est = f_true + d_f * rng.uniform() * error / np.linalg.norm(error)
        f3 = np.array([f_est[0], f_est[1], 0.0])
        pc.observe(f3, np.array([*v, 0.0]), DT)
        k_brake = bound.step(k_est, stiffness - k_est)
        d_brake = bound_d.step(d_est, damping - d_est) if damping_term else 0.0
        cmd = np.array([*(_circle_v(t, 1.0, omega) + admittance * f_est), 0.0])
        cmd = pc.limit(f3, cmd, DT, k_brake, d_brake).cmd_world[:2]
        # the base: last period's command (the lag), reached within the acceleration bound
        dv = cmd_prev - v
        n = float(np.linalg.norm(dv))
        v_new = v + (dv if n <= decel * DT else dv * (decel * DT / n))
        cmd_prev = cmd
        true_energy += float(f_true @ v_new) * DT
        lowest = min(lowest, true_energy)
        p, v = p + v_new * DT, v_new
    spring = 1.0 + reserve  # the tank's cap plus the reserve
    return lowest, -reserve - 0.02 * spring - 1e-3


@settings(max_examples=60, deadline=None)
@given(
    stiffness=st.one_of(
        st.floats(min_value=30.0, max_value=1500.0), st.floats(min_value=1500.0, max_value=2500.0)
    ),
    damping=st.floats(min_value=2.0, max_value=80.0),
    lead_s=st.floats(min_value=-0.6, max_value=0.6),
    scale=st.floats(min_value=0.7, max_value=1.35),
    stop_s=st.floats(min_value=0.2, max_value=5.0),
    admittance=st.floats(min_value=0.0, max_value=0.02),
    collapse=st.floats(min_value=0.0, max_value=1.0),
    seed=st.integers(0, 2**16),
)
def test_a_collapsed_stiffness_estimate_cannot_drive_the_robot_past_a_stiff_partner(
    stiffness, damping, lead_s, scale, stop_s, admittance, collapse, seed
):
    """The mechanism of the -5.0 J random partner (generator seed 9002): a stiff, lightly damped
    partner leads, the stiffness *estimate* collapses (here: to ``collapse`` x the truth, from
    the first tick), the robot runs on an admittance and cannot stop at once (acceleration
    bounded at the braking reserve's deceleration, one period of lag), and the partner's hand
    then stops dead at ``stop_s``. With the braking reserve computed from
    :class:`BrakingStiffness` (the estimate's upper confidence bound, its standard deviation
    being the truth's distance from the estimate) the person's true energy stays >= -E0
    (tolerance 2 % of the largest spring energy the tank may hold + 1e-3 J: the discrete
    braking against the continuous bound). Partners 30-2500 N/m, 2-80 N s/m, lead +-0.6 s,
    scale 0.7-1.35, force estimate within dF in a random direction. The damping's bound is
    passed as ``brake_damping`` passes it (its estimate collapsed the same way, bounded the same
    way): without it a damped partner whose hand stops dead takes the work of their damping
    against the braking base, which no reserve held (``make fuzz`` found -0.535 J for a soft
    30 N/m, 48 N s/m partner; see the next test)."""
    lowest, floor = _damped_partner_stops_dead(
        stiffness, damping, lead_s, scale, stop_s, admittance, collapse, seed
    )
    assert lowest >= floor


def test_without_its_damping_term_the_braking_reserve_misses_a_damped_partner_who_stops():
    """Why the previous test passes the damping's bound (``brake_damping``): a soft, well damped
    partner (30 N/m, 48 N s/m) whose hand stops dead at 1 s while the robot leads at 0.47 m/s
    meets it with ``D v`` = 23 N at once; braking at 1 m/s^2 the robot then gives them
    ``D int u^2 dt`` (about 1.8 J) that the stiffness-only reserve (the spring's work over the
    stopping distance, a few mJ at 30 N/m) never held: their energy ends below -E0 (-0.535 J,
    found by ``make fuzz``). With the damping term it stays at 0."""
    args = (30.0, 48.0, 0.0, 0.75, 1.0, 0.0, 0.0, 0)
    lowest, floor = _damped_partner_stops_dead(*args, damping_term=False)
    assert lowest < floor
    lowest, floor = _damped_partner_stops_dead(*args)
    assert lowest >= 0.0


def test_braking_stiffness_does_not_collapse():
    """The bound is at least the floor, the estimate plus n standard deviations (counted up to
    std_max) and the largest estimate of the last memory_s; a collapse is held for memory_s."""
    b = BrakingStiffness(100.0, 2.0, 0.1, DT, std_max_n_per_m=50.0)  # 5 ticks of memory
    assert b.step(40.0, 10.0) == pytest.approx(100.0)  # the floor
    assert b.step(1500.0, 200.0) == pytest.approx(1600.0)  # 1500 + 2 x min(200, 50)
    for _ in range(4):  # collapsed: the peak held over the window (5 ticks)
        assert b.step(0.0, 0.0) == pytest.approx(1500.0)
    assert b.step(0.0, 0.0) == pytest.approx(100.0)  # forgotten after memory_s
    assert math.isinf(b.step(math.nan, math.inf))  # non-finite: no bound (was the floor)
    with pytest.raises(ValueError):
        BrakingStiffness(-1.0, 0.0, 0.0, DT)


@settings(max_examples=60, deadline=None)
@given(
    ks=st.lists(st.tuples(st.floats(0.0, 3000.0), st.floats(0.0, 500.0)), min_size=1, max_size=40),
    memory_ticks=st.integers(0, 10),
    sigmas=st.floats(0.0, 3.0),
)
def test_braking_stiffness_is_the_window_peak_or_the_confidence_bound(ks, memory_ticks, sigmas):
    """Against a direct evaluation (1e-9 relative): max(floor, K + n min(sd, cap), max K over
    the last memory ticks)."""
    b = BrakingStiffness(10.0, sigmas, memory_ticks * DT, DT, std_max_n_per_m=150.0)
    for i, (k, sd) in enumerate(ks):
        got = b.step(k, sd)
        want = max(10.0, k + sigmas * min(sd, 150.0))
        if memory_ticks:
            want = max(want, max(kk for kk, _ in ks[max(0, i - memory_ticks + 1) : i + 1]))
        assert got == pytest.approx(want, rel=1e-9)


def test_a_controller_without_the_kalman_estimate_does_not_import_filterpy() -> None:
    """filterpy's package imports scipy.stats (~0.6 s of every compare worker): only a
    controller that runs the impedance estimate may pay for it (a fresh interpreter)."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "from dancempc import config as cfg\n"
        "from dancempc.simulate import make_plant\n"
        "from dancempc.controller import Controller\n"
        "c = cfg.load('experiments/ccl_push.yaml').with_updates({'corrector.mode': 'mpc'})\n"
        "Controller(c, make_plant(c, np.random.default_rng(0)))\n"
        "print('filterpy' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
    )
    assert out.stdout.strip().splitlines()[-1] == "False"


# ------------------------------------------------------------------------ start-up guard
def _guard(k_max=2500.0, energy=0.25, release=8.0, decel=1.0, lag=0.05, delay=0.12):
    return StartupGuard(k_max, energy, release, decel, lag, delay, DT, 80.0)


def test_startup_guard_radius_and_speed():
    """x_s = sqrt(2 E_s / K_max); the largest speed's stopping distance is the room left."""
    g = _guard()
    assert g.radius_m == pytest.approx(math.sqrt(0.5 / 2500.0), rel=1e-12)
    for used in (0.0, 0.004, 0.01):
        s = g.speed_max_mps(used)
        assert s * 0.05 + s * s / 2.0 == pytest.approx(g.radius_m - used, rel=1e-9)
    assert g.speed_max_mps(g.radius_m) == 0.0
    assert g.speed_max_mps(1.0) == 0.0


def test_startup_guard_bad_parameters_raise():
    with pytest.raises(ValueError, match="stiffness_max_n_per_m"):
        StartupGuard(0.0, 0.25, 12.0, 1.0, 0.05, 0.12, DT)
    with pytest.raises(ValueError, match="decel_mps2"):
        StartupGuard(2500.0, 0.25, 12.0, math.inf, 0.05, 0.12, DT)
    with pytest.raises(ValueError):
        StartupGuard(2500.0, -1.0, 12.0, 1.0, 0.05, 0.12, DT)


def _base_step(v, cmd_prev, decel):
    """The test base: last period's command (one period of lag), within an acceleration bound."""
    dv = cmd_prev - v
    n = float(np.linalg.norm(dv))
    return v + (dv if n <= decel * DT else dv * (decel * DT / n))


@settings(max_examples=80, deadline=None)
@given(
    stiffness=st.floats(min_value=30.0, max_value=2500.0),
    damping=st.floats(min_value=0.0, max_value=80.0),
    error_n=st.floats(min_value=0.0, max_value=3.0),
    deadband_n=st.floats(min_value=0.0, max_value=8.0),
    seed=st.integers(0, 2**16),
)
def test_startup_guard_bounds_the_energy_against_a_partner_at_rest(
    stiffness, damping, error_n, deadband_n, seed
):
    """A partner whose hand is at rest where the robot starts (one behind the music), of any
    stiffness up to K_max and damping up to 80 N s/m; the sensed force is the true force
    0.12 s late, dead-banded and off by up to 3 N in any direction; the robot is commanded
    anything up to 0.6 m/s; the base lags a period and decelerates at most at the guard's
    bound. The guard never releases, keeps the robot within x_s of its start (tolerance one
    period's travel at its speed bound: the discrete base) and the person's true energy stays
    >= -(E_s + D int |v|^2 dt) (1e-3 J: the discrete sum)."""
    rng = np.random.default_rng(seed)
    decel = 1.0
    g = _guard(decel=decel)
    delay = 6  # ticks: 0.12 s
    p, v, cmd_prev = np.zeros(2), np.zeros(2), np.zeros(2)
    true_energy, lowest, dissipated = 0.0, 0.0, 0.0
    history: list[np.ndarray] = []
    for _ in range(150):
        f_true = stiffness * (0.0 - p) + damping * (0.0 - v)
        history.append(f_true)
        sensed = history[-1 - delay] if len(history) > delay else np.zeros(2)
        e = rng.normal(size=2)
        sensed = sensed + error_n * rng.uniform() * e / np.linalg.norm(e)
        if np.linalg.norm(sensed) < deadband_n:
            sensed = np.zeros(2)
        cmd = rng.uniform(-0.6, 0.6, size=2)
        cmd = g.step(p, v, np.array([*cmd, 0.3]), sensed)
        assert cmd[2] == 0.3  # the yaw rate passes
        v_new = _base_step(v, cmd_prev, decel)
        cmd_prev = cmd[:2]
        f_next = stiffness * (0.0 - p) + damping * (0.0 - v_new)
        true_energy += float(f_next @ v_new) * DT
        dissipated += damping * float(v_new @ v_new) * DT
        lowest = min(lowest, true_energy)
        p, v = p + v_new * DT, v_new
        assert float(np.linalg.norm(p)) <= g.radius_m + g.speed_max_mps(0.0) * DT
    assert not g.released
    assert lowest >= -(0.25 * stiffness / 2500.0 * 1.1 + dissipated) - 1e-3


@settings(max_examples=60, deadline=None)
@given(
    stiffness=st.floats(min_value=30.0, max_value=2500.0),
    damping=st.floats(min_value=0.0, max_value=80.0),
    hand_speed=st.floats(min_value=0.1, max_value=0.6),
    angle=st.floats(min_value=-math.pi, max_value=math.pi),
    seed=st.integers(0, 2**16),
)
def test_startup_guard_releases_a_partner_who_leads_away(
    stiffness, damping, hand_speed, angle, seed
):
    """A partner who walks away from the start at ``hand_speed`` in any direction (the robot
    commanded anything, so it may sit in the guard's disc on the far side) is felt and releases
    the robot, at the latest once their force, 0.12 s late, exceeds what a hand at rest could
    make (K_max x_s + D_max s_max) plus the release force, the 3 N error and what the robot's
    own offset and speed take off (K x_s + D s_max): t <= 0.12 s + 2 periods + that / (K v_h).
    Once released, commands pass unchanged."""
    rng = np.random.default_rng(seed)
    g = _guard()
    delay = 6
    u = np.array([math.cos(angle), math.sin(angle)])
    s_max = g.speed_max_mps(0.0)
    need = (2500.0 + stiffness) * g.radius_m + (80.0 + damping) * s_max + 8.0 + 3.0
    bound = 0.12 + 2 * DT + need / (stiffness * hand_speed)
    p, v, cmd_prev = np.zeros(2), np.zeros(2), np.zeros(2)
    history: list[np.ndarray] = []
    for k in range(int(bound / DT) + 2):
        hand = hand_speed * k * DT * u
        history.append(stiffness * (hand - p) + damping * (hand_speed * u - v))
        sensed = history[-1 - delay] if len(history) > delay else np.zeros(2)
        e = rng.normal(size=2)
        sensed = sensed + 3.0 * rng.uniform() * e / np.linalg.norm(e)
        cmd = g.step(p, v, np.array([*rng.uniform(-0.6, 0.6, size=2), 0.0]), sensed)
        v_new = _base_step(v, cmd_prev, 1.0)
        cmd_prev = cmd[:2]
        p, v = p + v_new * DT, v_new
        if g.released:
            break
    assert g.released
    assert g.release_tick is not None and g.release_tick * DT <= bound
    free = np.array([0.7, -0.4, 0.1])
    assert np.array_equal(g.step(p, v, free, np.zeros(2)), free)


def test_startup_guard_stops_on_non_finite_odometry_and_passes_the_yaw_rate():
    """Not released, a non-finite position or velocity stops the planar command (the yaw rate
    passes), a non-finite first position is not taken as the start, and a non-finite force
    does not release it."""
    g = _guard()
    cmd = np.array([0.05, 0.0, 0.2])
    out = g.step(np.array([math.nan, 0.0]), np.zeros(2), cmd, np.array([math.nan, 50.0]))
    assert np.array_equal(out, [0.0, 0.0, 0.2]) and not g.released
    out = g.step(np.zeros(2), np.array([0.0, math.inf]), cmd, np.zeros(2))
    assert np.array_equal(out, [0.0, 0.0, 0.2]) and not g.released
    # the start is the first finite position: a slow command passes from there
    assert np.array_equal(g.step(np.zeros(2), np.zeros(2), cmd, np.zeros(2)), cmd)


@settings(max_examples=80, deadline=None)
@given(
    kind=st.sampled_from(["omni3", "mecanum4", "differential"]),
    direction=st.floats(min_value=-math.pi, max_value=math.pi),
    fraction=st.floats(min_value=0.0, max_value=1.0),
    omega_fraction=st.floats(min_value=-0.5, max_value=0.5),
)
def test_sure_deceleration_stops_the_motor_model_within_the_braking_distance(
    kind, direction, fraction, omega_fraction
):
    """The motors of the plants (MotorModel, 1 kHz) brake the planar velocity from any direction
    and speed the wheels allow (the yaw rate held) to rest within the braking reserve's distance
    ``s (tau + dt) + s^2 / (2 a)`` with ``a = sure_deceleration_mps2`` (1e-4 m); the spectral
    norm's deceleration is never larger, and some direction needs the whole wheel limit."""
    from dancempc.config import DriveConfig
    from dancempc.following import sure_deceleration_mps2
    from dancempc.robot.drive import Drive, MotorModel

    drive = Drive(DriveConfig(kind=kind))
    jac = drive.jacobian_body
    accel = drive.wheel_accel_limit_radps2
    a = sure_deceleration_mps2(jac, accel)
    assert a >= accel / float(np.linalg.norm(jac[:, :2], 2)) - 1e-12
    rows = np.hypot(jac[:, 0], jac[:, 1])
    i = int(np.argmax(rows))  # braking along this wheel's row asks it for exactly the limit
    assert a * rows[i] == pytest.approx(accel, rel=1e-12)
    u = np.array([math.cos(direction), math.sin(direction)])
    if not drive.holonomic:
        u = np.array([1.0 if u[0] >= 0.0 else -1.0, 0.0])
    omega = omega_fraction * drive.wheel_speed_limit_radps / max(abs(jac[:, 2]).max(), 1e-9)
    w_planar = jac[:, :2] @ u
    room = drive.wheel_speed_limit_radps - np.abs(jac[:, 2] * omega)
    s = fraction * float(np.min(room / np.maximum(np.abs(w_planar), 1e-12)))
    motors = MotorModel(drive)
    motors.reset(jac @ np.array([*(s * u), omega]))
    tau, h = drive.config.motor_time_constant_s, 1e-3
    hold = np.array([0.0, 0.0, omega])
    distance = 0.0
    for _ in range(5000):
        body = drive.body_twist(motors.step(jac @ hold, h))
        distance += math.hypot(body[0], body[1]) * h
    assert math.hypot(*drive.body_twist(motors.speeds_radps)[:2]) < 1e-6
    dt = 0.02
    assert distance <= s * (tau + dt) + s * s / (2.0 * a) + 1e-4


@pytest.mark.parametrize("kind", ["omni3", "mecanum4", "differential"])
def test_sure_deceleration_is_the_largest_every_direction_allows(kind):
    """Braking along the direction of the Jacobian's largest planar row from the wheels' speed
    limit, the MotorModel needs at least ``s^2 / (2 a)``: no deceleration above
    sure_deceleration_mps2 is sure in every direction (the spectral norm's 1.02 m/s^2 for omni3
    is below it: 1.25 m/s^2)."""
    from dancempc.config import DriveConfig
    from dancempc.following import sure_deceleration_mps2
    from dancempc.robot.drive import Drive, MotorModel

    drive = Drive(DriveConfig(kind=kind))
    jac = drive.jacobian_body
    a = sure_deceleration_mps2(jac, drive.wheel_accel_limit_radps2)
    rows = np.hypot(jac[:, 0], jac[:, 1])
    u = jac[int(np.argmax(rows)), :2] / rows.max()
    s = 0.999 * drive.wheel_speed_limit_radps / float(np.max(np.abs(jac[:, :2] @ u)))
    motors = MotorModel(drive)
    motors.reset(jac @ np.array([*(s * u), 0.0]))
    distance = 0.0
    for _ in range(5000):
        body = drive.body_twist(motors.step(np.zeros(drive.n_wheels), 1e-3))
        distance += math.hypot(body[0], body[1]) * 1e-3
    assert distance >= s * s / (2.0 * a) * (1.0 - 1e-3)
    if kind == "omni3":
        assert a == pytest.approx(1.25, rel=1e-12)
    with pytest.raises(ValueError, match="acceleration limit"):
        sure_deceleration_mps2(jac, 0.0)


def _routine_reference():
    """The partner scenarios' routine (CCL + CCR, 10 s)."""
    from dancempc import config as cfg
    from dancempc.reference import build_reference
    from tests.conftest import REPO

    return build_reference(cfg.load(REPO / "experiments" / "partners" / "default.yaml").reference)


def _rotation(phi):
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s], [s, c]])


def _run_partner_phase(ref, lead, scale, phi, offset, noise_m, seed, lead_max=1.0, rate_max=0.5):
    """A partner on the routine scaled by ``scale`` about its start, ``lead`` s ahead, hand seen
    with white noise; the whole world rotated by ``phi`` and shifted by ``offset``."""
    from dancempc.following import PartnerPhase

    rot = _rotation(phi)
    o = ref.start_pose[:2]
    ph = PartnerPhase(
        lambda t: ref.velocity(t)[:, :2] @ rot.T, ref.duration_s, DT, rate_max, lead_max, 2.0
    )
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(round(ref.duration_s / DT))):
        t = k * DT
        p = o + scale * (ref.pose(t + lead)[:2] - o)
        hand = rot @ p + offset + rng.normal(0.0, noise_m, 2)
        s = ph.step(t, hand)
        out.append((t, s - (t + DT), ph.lead_s))
    return np.array(out)


@settings(max_examples=25, deadline=None)
@given(
    lead=st.floats(min_value=-0.6, max_value=0.6),
    scale=st.floats(min_value=0.7, max_value=1.35),
    phi=st.floats(min_value=-math.pi, max_value=math.pi),
    offset=st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
    noise_m=st.floats(min_value=0.0, max_value=0.002),
    seed=st.integers(0, 2**16),
)
def test_partner_phase_converges_to_the_true_lead(lead, scale, phi, offset, noise_m, seed):
    """Any lead in +-0.6 s, a figure 0.7-1.35 times the music's, any rigid motion of the world,
    a hand seen with up to 2 mm of white noise: once the 2 s window is full and the phase had
    time to slew (|lead| / 0.5 s), while the reference moves (t in [3, 8.5] s), each tick's
    lead estimate is within ``0.005 s + 45 s/m x noise`` of the truth (0.095 s at 2 mm: a
    tick's estimate is one correlation peak, and a circle's peak is flat; the worst of 70 drawn
    partners was 0.076 s at 2 mm, 0.036 s at 1 mm, 0 without noise), its mean over the window
    within ``0.002 s + 2.5 s/m x noise`` (no bias: the hand's velocity, a difference over the
    last tick, is the one half a tick back; read at the tick it put every lead 10 ms short,
    found by ``make fuzz``), and the phase within 0.06 s of t + lead; the phase never comes
    within 0.3 s of its 1 s bound (the force-integrating PhaseFollower sat there for a partner
    0.3 s ahead)."""
    ref = _routine_reference()
    r = _run_partner_phase(ref, lead, scale, phi, np.array(offset), noise_m, seed)
    settled = (r[:, 0] >= 3.0) & (r[:, 0] <= 8.5)
    assert np.max(np.abs(r[settled, 2] - lead)) <= 0.005 + 45.0 * noise_m
    assert abs(np.mean(r[settled, 2] - lead)) <= 0.002 + 2.5 * noise_m
    assert np.max(np.abs(r[settled, 1] - lead)) <= 0.06
    assert np.max(np.abs(r[:, 1])) <= 1.0 - 0.3


@settings(max_examples=10, deadline=None)
@given(
    lead=st.floats(min_value=-0.6, max_value=0.6),
    scale=st.floats(min_value=0.7, max_value=1.35),
    phi=st.floats(min_value=-math.pi, max_value=math.pi),
)
def test_a_noise_free_partner_phase_reads_the_lead_without_a_half_tick_bias(lead, scale, phi):
    """Without noise every settled tick's lead is the truth within 1 ms (the parabola's
    refinement of the correlation peak; 0.33 ms seen): read at the tick instead of half a tick
    back, the hand's velocity made every lead 10 ms (dt / 2) short."""
    ref = _routine_reference()
    r = _run_partner_phase(ref, lead, scale, phi, np.zeros(2), 0.0, 0)
    settled = (r[:, 0] >= 3.0) & (r[:, 0] <= 8.5)
    assert np.max(np.abs(r[settled, 2] - lead)) <= 1e-3


def test_partner_phase_is_invariant_under_scale_and_rigid_motion():
    """Noise-free: a larger figure, a rotated and shifted world give the same estimates
    (1e-9 s); the correlation's peak does not depend on the partner's speed or frame."""
    ref = _routine_reference()
    a = _run_partner_phase(ref, 0.25, 1.0, 0.0, np.zeros(2), 0.0, 0)
    b = _run_partner_phase(ref, 0.25, 1.3, 2.0, np.array([3.0, -1.0]), 0.0, 0)
    np.testing.assert_allclose(a[:, 1:], b[:, 1:], atol=1e-9)


def test_partner_phase_rate_and_lead_are_bounded_and_it_holds_without_motion():
    """A partner far ahead of the search (2 s) cannot push the phase past 1 s or faster than
    1 +- r_max; a partner unseen leaves the lead where it was (exactly); one standing still
    gives no timing: the phase stays on the music."""
    from dancempc.following import PartnerPhase

    ref = _routine_reference()
    r = _run_partner_phase(ref, 2.0, 1.0, 0.0, np.zeros(2), 0.0, 0, lead_max=1.0, rate_max=0.3)
    assert np.max(np.abs(r[:, 1])) <= 1.0 + 1e-12
    rates = np.diff(r[:, 1]) / DT
    assert np.all(np.abs(rates) <= 0.3 + 1e-9)

    def make():
        return PartnerPhase(lambda t: ref.velocity(t)[:, :2], ref.duration_s, DT, 0.5, 1.0, 2.0)

    ph = make()
    o = ref.start_pose[:2]
    for k in range(150):
        ph.step(k * DT, o + (ref.pose(k * DT + 0.4)[:2] - o))
    held = ph.lead_s
    assert held == pytest.approx(0.4, abs=0.05)
    for k in range(150, 250):
        ph.step(k * DT, None)
    assert ph.lead_s == held
    still = make()
    for k in range(200):
        s = still.step(k * DT, o)
    assert still.lead_s == 0.0 and s == pytest.approx(200 * DT, abs=1e-9)
    with pytest.raises(ValueError, match="window_s"):
        PartnerPhase(lambda t: ref.velocity(t)[:, :2], 1.0, DT, window_s=DT)


@settings(max_examples=60, deadline=None)
@given(
    log_k=st.floats(min_value=1.0, max_value=5.0),
    log_d=st.floats(min_value=0.0, max_value=3.0),
    force_max=st.floats(min_value=20.0, max_value=250.0),
    lead_s=st.floats(min_value=-0.6, max_value=0.6),
    scale=st.floats(min_value=0.7, max_value=1.35),
    stop_s=st.floats(min_value=0.2, max_value=5.0),
    admittance=st.floats(min_value=0.0, max_value=0.02),
    k_est=st.floats(min_value=0.0, max_value=1e5),
    seed=st.integers(0, 2**16),
)
@example(  # issue 19: drawn only when local constants were in the pool; -0.530 J before
    log_k=2.625,
    log_d=3.0,
    force_max=20.0,
    lead_s=0.0,
    scale=0.75,
    stop_s=0.5,
    admittance=0.0,
    k_est=0.0,
    seed=0,
)
def test_a_force_bounded_braking_reserve_is_passive_with_a_partner_of_any_stiffness(
    log_k, log_d, force_max, lead_s, scale, stop_s, admittance, k_est, seed
):
    """``brake_force_max_n``: partners of 10 to 1e5 N/m and 1 to 1000 N s/m (log-uniform), whose
    force saturates at ``F_max`` (20-250 N), lead +-0.6 s, scale 0.7-1.35; the stiffness the
    controller is told is anything (0 to 1e5 N/m, unused); the robot runs on an admittance with
    one period of lag at a bounded acceleration; the partner's hand stops dead at ``stop_s``.
    The person's true energy stays >= -E0 (tolerance 1e-6 J: with the force bound the
    per-tick invariant is exact, the base's discrete braking is covered by the lag of two
    periods, one for the command's delay, one for the discrete ramp's half-period and margin).
    The stiffness-based reserve with a collapsed estimate fails the same test (below)."""
    stiffness, damping = 10.0**log_k, 10.0**log_d
    lowest = _force_bounded_partner_run(
        stiffness, damping, force_max, lead_s, scale, stop_s, admittance, k_est, seed, True
    )
    assert lowest >= -0.5 - 1e-6


@settings(max_examples=80, deadline=None)
@given(
    log_k=st.floats(min_value=1.0, max_value=5.0),
    log_d=st.floats(min_value=0.0, max_value=3.0),
    force_max=st.one_of(st.just(math.inf), st.floats(min_value=20.0, max_value=250.0)),
    lead_s=st.floats(min_value=-0.6, max_value=0.6),
    scale=st.floats(min_value=0.7, max_value=1.35),
    stop_s=st.floats(min_value=0.2, max_value=5.0),
    admittance=st.floats(min_value=0.0, max_value=0.02),
    seed=st.integers(0, 2**16),
)
def test_a_braking_reserve_with_the_damping_is_passive_with_a_partner_of_any_impedance(
    log_k, log_d, force_max, lead_s, scale, stop_s, admittance, seed
):
    """The stiffness-based reserve with its damping term (``D (s^2 lag + s^3 / (3 a))``), told
    the partner's stiffness and damping: partners of 10 to 1e5 N/m and 1 to 1000 N s/m
    (log-uniform), unbounded or saturating at 20-250 N, lead +-0.6 s, scale 0.7-1.35, the hand
    stopping dead at ``stop_s``, the closed loop of the test above. The person's true energy
    stays >= -E0 (tolerance 1e-6 J: the base's discrete braking is covered by the lag of two
    periods). Without the damping term the partner of the test below takes -7.8 J."""
    stiffness, damping = 10.0**log_k, 10.0**log_d
    args = (stiffness, damping, force_max, lead_s, scale, stop_s, admittance, stiffness, seed)
    lowest = _force_bounded_partner_run(*args, False, d_est=damping)
    assert lowest >= -0.5 - 1e-6


def _force_bounded_partner_run(
    stiffness,
    damping,
    force_max,
    lead_s,
    scale,
    stop_s,
    admittance,
    k_est,
    seed,
    bounded,
    d_est=0.0,
    ticks=300,
):
    """The lowest true energy the person put in [J] (the closed loop of the test above over
    ``ticks`` periods; the reserve is told the stiffness ``k_est`` and the damping ``d_est``)."""
    rng = np.random.default_rng(seed)
    reserve, d_f, decel = 0.5, 3.0, 1.0
    pc = PassivityController(
        reserve,
        force_uncertainty_n=d_f,
        storage_max_j=2.0,
        brake_decel_mps2=decel,
        brake_lag_s=2.0 * DT,
        brake_force_max_n=force_max if bounded else math.inf,
    )
    omega = 2.0 * math.pi / 5.0
    p, v, cmd_prev, true_energy, lowest = np.zeros(2), np.zeros(2), np.zeros(2), 0.0, 0.0
    for k in range(ticks):
        t = k * DT
        th = min(t, stop_s)  # the hand stops dead at stop_s
        hand = _circle(th + lead_s, scale, omega) - _circle(lead_s, scale, omega)
        hand_v = _circle_v(th + lead_s, scale, omega) if t < stop_s else np.zeros(2)
        f_true = stiffness * (hand - p) + damping * (hand_v - v)
        size = float(np.linalg.norm(f_true))
        if size > force_max:
            f_true = f_true * (force_max / size)
        error = rng.normal(size=2)
        f_est = f_true + d_f * rng.uniform() * error / np.linalg.norm(error)
        f3 = np.array([f_est[0], f_est[1], 0.0])
        pc.observe(f3, np.array([*v, 0.0]), DT)
        cmd = np.array([*(_circle_v(t, 1.0, omega) + admittance * f_est), 0.0])
        cmd = pc.limit(f3, cmd, DT, k_est, d_est).cmd_world[:2]
        dv = cmd_prev - v
        n = float(np.linalg.norm(dv))
        v_new = v + (dv if n <= decel * DT else dv * (decel * DT / n))
        cmd_prev = cmd
        true_energy += float(f_true @ v_new) * DT
        lowest = min(lowest, true_energy)
        p, v = p + v_new * DT, v_new
    return lowest


def test_a_force_bounded_reserve_stays_passive_long_after_the_partner_stops():
    """The closed loop above, 20 s: a partner of 422 N/m and 1000 N s/m saturating at 20 N
    stops dead at 0.5 s while the robot runs at 0.4 m/s. Until issue 19's fix the reserve
    ``F_max d`` was short of what the observer counts while braking (``F_max + 2 dF`` per
    metre), the observer ended below its floor, and the yields of the deficit, unchecked
    against braking, chattered the base against the partner's damper: the person's energy fell
    to -0.53 J in 6 s and -2.17 J in 20 s (reserve 0.5 J). Now it never goes below 0."""
    args = (10.0**2.625, 1000.0, 20.0, 0.0, 0.75, 0.5, 0.0, 0.0, 0, True)
    assert _force_bounded_partner_run(*args, ticks=1000) >= -1e-9


@settings(max_examples=80, deadline=None)
@given(
    speed0=st.floats(min_value=0.0, max_value=1.0),
    force_max=st.floats(min_value=1.0, max_value=250.0),
    d_f=st.floats(min_value=0.0, max_value=10.0),
    bound=st.floats(min_value=0.0, max_value=20.0),
    decel=st.floats(min_value=0.5, max_value=3.0),
    lag=st.floats(min_value=0.0, max_value=0.1),
    angle=st.floats(-math.pi, math.pi),
)
def test_a_force_bounded_braking_reserve_covers_what_the_observer_counts_while_braking(
    speed0, force_max, d_f, bound, decel, lag, angle
):
    """A robot at ``speed0`` (any direction) brakes after ``lag`` at ``decel`` against the
    partner's whole force ``F_max``, the estimate a further ``dF_t`` (``set_force_error``)
    against the motion: the observer's count of the braking (``F . v - dF |v|`` per tick,
    integrated at 1 ms) never falls by more than ``braking_energy_j`` (+ one step). Before
    issue 19's fix the reserve was ``F_max d`` and the observer counted up to
    ``(F_max + dF_t + dF) d``."""
    pc = PassivityController(
        1.0,
        force_uncertainty_n=d_f,
        storage_max_j=math.inf,
        brake_decel_mps2=decel,
        brake_lag_s=lag,
        brake_force_max_n=force_max,
    )
    pc.set_force_error(bound)
    d_t = max(bound, d_f)
    u = np.array([math.cos(angle), math.sin(angle)])
    f_est = -(force_max + d_t) * u  # the whole force against the motion, the estimate worse
    reserve = pc.braking_energy_j(np.array([*f_est, 0.0]), speed0 * u, 0.0)
    h, v, t = 1e-3, speed0, 0.0
    while v > 0.0:
        pc.observe(np.array([*f_est, 0.0]), np.array([*(v * u), 0.0]), h)
        t += h
        if t >= lag:
            v -= decel * h
    step = (force_max + 2.0 * d_t) * speed0 * h  # one step of the left sum's excess
    assert -pc.energy_j <= reserve + step + 1e-9


@settings(max_examples=80, deadline=None)
@given(
    deficit=st.floats(min_value=0.0, max_value=3.0),
    reserve=st.floats(min_value=0.0, max_value=2.0),
    stiffness=st.floats(min_value=0.0, max_value=2000.0),
    damping=st.one_of(st.just(0.0), st.floats(min_value=0.0, max_value=1000.0)),
    force_max=st.one_of(st.just(math.inf), st.floats(min_value=5.0, max_value=250.0)),
    f=st.tuples(finite, finite),
    cmd=st.tuples(speed, speed),
)
def test_after_a_measured_deficit_no_command_lowers_the_worst_case_after_braking(
    deficit, reserve, stiffness, damping, force_max, f, cmd
):
    """The base did not do what it was told and the observer is ``deficit`` below its floor:
    the limited command never lowers the worst case after braking below where standing still
    leaves it, ``E + g(v) dt - B(v) >= E`` (1e-6 J; ``g`` the power's lower bound, ``B`` the
    braking reserve, stiffness-based or force-bounded). Standing still always does. Before
    issue 19's fix a deficit skipped the braking check and yielded up to ``yield_max_mps``
    along the force, whatever stopping that motion would cost."""
    d_f = 3.0
    pc = PassivityController(
        reserve,
        force_uncertainty_n=d_f,
        storage_max_j=2.0,
        brake_decel_mps2=1.0,
        brake_lag_s=0.04,
        brake_force_max_n=force_max,
        split=True,
    )
    # a flow out the limit did not plan (the base's lag): the planar port below its floor
    floor = -0.5 * reserve
    pc.observe(np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), (deficit - floor) / 4.0)
    energy = pc.channel_energies_j[0]
    assert energy == pytest.approx(floor - deficit, abs=1e-9)
    force = np.array([*f, 0.0])
    u = pc.limit(force, np.array([*cmd, 0.0]), DT, stiffness, damping).cmd_world
    g = f[0] * u[0] + f[1] * u[1] - d_f * math.hypot(u[0], u[1])
    brake = pc.braking_energy_j(force, u, stiffness, damping)
    assert energy + g * DT - brake >= energy - 1e-6


@settings(max_examples=60, deadline=None)
@given(
    deficit=st.floats(min_value=-1.0, max_value=3.0),
    stiffness=st.floats(min_value=0.0, max_value=2000.0),
    damping=st.floats(min_value=0.0, max_value=500.0),
    force_max=st.one_of(st.just(math.inf), st.floats(min_value=5.0, max_value=250.0)),
    f=st.tuples(finite, finite, st.floats(-20.0, 20.0)),
    cmd=st.tuples(speed, speed, speed),
    angle=st.floats(-math.pi, math.pi),
    mirror=st.booleans(),
)
def test_the_limited_command_turns_and_mirrors_with_the_world(
    deficit, stiffness, damping, force_max, f, cmd, angle, mirror
):
    """A rotation of the world (and a mirror, ``y -> -y``: the torque and the yaw rate change
    sign) rotates and mirrors the limited command (1e-6), above or below the floor (``deficit``
    < 0: above it): the braking check of the deficit has no preferred direction."""

    def make():
        pc = PassivityController(
            1.0,
            force_uncertainty_n=3.0,
            storage_max_j=2.0,
            brake_decel_mps2=1.25,
            brake_lag_s=0.04,
            brake_force_max_n=force_max,
            split=True,
        )
        # the planar port at -0.5 - deficit (the same in every frame): a flow out (4 W) or in
        energy = -0.5 - deficit
        if energy < 0.0:
            pc.observe(np.array([1.0, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), -energy / 4.0)
        else:
            pc.observe(np.array([10.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), energy / 7.0)
        assert pc.channel_energies_j[0] == pytest.approx(energy, abs=1e-12)
        return pc

    c, s_ = math.cos(angle), math.sin(angle)
    m = -1.0 if mirror else 1.0

    def world(x):  # mirror y, then rotate; the twist channel flips with the mirror
        x = np.array([x[0], m * x[1], m * x[2]])
        return np.array([c * x[0] - s_ * x[1], s_ * x[0] + c * x[1], x[2]])

    force, command = np.array(f, dtype=float), np.array(cmd, dtype=float)
    a = make().limit(force, command, DT, stiffness, damping).cmd_world
    b = make().limit(world(force), world(command), DT, stiffness, damping).cmd_world
    np.testing.assert_allclose(b, world(a), atol=1e-6)


def test_the_stiffness_based_reserve_without_the_damping_is_not_passive_with_any_partner():
    """The same closed loop (seed 1), a partner of 202 N/m and 380 N s/m whose force saturates at
    184 N, 0.42 s behind, scale 0.77, the hand stopping dead at 1.03 s: the stiffness-based
    reserve without its damping term, told the *true* stiffness, lets the person's energy fall
    below -E0 (-7.8 J measured: the damping's force ``D v`` meets the robot at once when the
    hand stops); with the damping term, or force-bounded, it stays >= -E0 (so the tests above
    could fail)."""
    args = (202.544, 380.296, 184.192, -0.421, 0.772, 1.032, 0.008, 202.544, 1)
    assert _force_bounded_partner_run(*args, False) < -0.5 - 1.0
    assert _force_bounded_partner_run(*args, False, d_est=380.296) >= -0.5 - 1e-6
    assert _force_bounded_partner_run(*args, True) >= -0.5 - 1e-6


# ------------------------------------------------------------------ sure credit (session 9)
@settings(max_examples=80, deadline=None)
@given(
    bound=st.floats(min_value=0.0, max_value=40.0),
    ticks=st.lists(
        st.tuples(finite, finite, speed, speed, st.floats(0.0, 1.0), st.floats(-math.pi, math.pi)),
        min_size=1,
        max_size=60,
    ),
)
def test_sure_credit_never_credits_energy_a_force_within_the_bound_could_not_have_put_in(
    bound, ticks
):
    """``credit_sure``: whenever a tick raises the planar port's energy, the rise is at most the
    true energy ``F_true . v dt`` of *every* force within ``dF_t`` (the controller's bound) of
    the estimate (checked at the worst one, 1e-9 J); a flow out is counted as the nominal
    observer counts it; and the sure port never holds more than the nominal one (1e-9 J)."""
    d_f = 3.0
    sure = PassivityController(1.0, force_uncertainty_n=d_f, storage_max_j=2.0, credit_sure=True)
    nominal = PassivityController(1.0, force_uncertainty_n=d_f, storage_max_j=2.0)
    for pc in (sure, nominal):
        pc.set_force_error(bound)
    d_t = max(bound, d_f)
    for fx, fy, vx, vy, size, angle in ticks:
        f, v = np.array([fx, fy, 0.0]), np.array([vx, vy, 0.0])
        before = sure.channel_energies_j[0]
        after = sure.observe(f, v, DT) - sure.channel_energies_j[1]
        nominal_flow = (fx * vx + fy * vy - d_f * math.hypot(vx, vy)) * DT
        if after > before + 1e-12:
            speed_ = math.hypot(vx, vy)
            worst = (fx * vx + fy * vy - d_t * speed_) * DT  # the force d_t against the motion
            assert after - before <= worst + 1e-9
            # any other force within the bound (size, angle): no less energy than the worst
            e = size * d_t * np.array([math.cos(angle), math.sin(angle)])
            assert after - before <= ((fx + e[0]) * vx + (fy + e[1]) * vy) * DT + 1e-9
        elif nominal_flow < 0.0:
            assert after == pytest.approx(before + nominal_flow, abs=1e-12)
        nominal.observe(f, v, DT)
        assert after <= nominal.channel_energies_j[0] + 1e-9


def test_sure_credit_is_the_nominal_observer_while_the_bound_is_its_own():
    """With the controller's bound at ``dF`` (or never set) the sure credit is the nominal
    observer exactly; a larger bound credits less and never below 0 for a positive flow."""
    a = PassivityController(1.0, force_uncertainty_n=3.0, storage_max_j=2.0, credit_sure=True)
    b = PassivityController(1.0, force_uncertainty_n=3.0, storage_max_j=2.0)
    rng = np.random.default_rng(3)
    for _ in range(200):
        f = np.array([*rng.normal(0.0, 20.0, 2), 0.0])
        v = np.array([*rng.normal(0.0, 0.4, 2), 0.0])
        assert a.observe(f, v, DT) == b.observe(f, v, DT)
    c = PassivityController(1.0, force_uncertainty_n=3.0, storage_max_j=2.0, credit_sure=True)
    c.set_force_error(20.0)
    assert c.observe(np.array([10.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]), DT) == 0.0
    c.set_force_error(5.0)
    e = c.observe(np.array([10.0, 0.0, 0.0]), np.array([0.5, 0.0, 0.0]), DT)
    assert e == pytest.approx((10.0 - 5.0) * 0.5 * DT, rel=1e-12)


@pytest.mark.parametrize(
    ("stiffness", "damping"),
    [(math.nan, 10.0), (150.0, math.nan), (math.inf, 0.0), (150.0, math.inf)],
)
def test_a_braking_reserve_told_no_number_holds_the_robot_still(stiffness, damping):
    """A stiffness or damping estimate that is not a finite number bounds nothing: the braking
    reserve counts it as unbounded and only standing still keeps the floor (the planar command
    scaled to 0, the twist left alone); with the same command and a finite estimate the robot
    moves. Until session 10 a non-finite damping counted as 0 (optimistic)."""
    pc = PassivityController(2.0, brake_decel_mps2=1.25, brake_lag_s=0.07)
    pc.observe(np.array([5.0, 0.0, 0.0]), np.array([0.2, 0.0, 0.0]), DT)
    cmd = np.array([0.3, 0.1, 0.2])
    assert math.isinf(pc.braking_energy_j(np.array([5.0, 0.0]), cmd[:2], stiffness, damping))
    out = pc.limit(np.array([5.0, 0.0, 0.0]), cmd, DT, stiffness, damping).cmd_world
    assert out[0] == 0.0 and out[1] == 0.0 and out[2] == pytest.approx(0.2)
    moving = pc.limit(np.array([5.0, 0.0, 0.0]), cmd, DT, 150.0, 10.0).cmd_world
    assert np.hypot(*moving[:2]) > 0.05


def test_the_braking_stiffness_of_a_non_finite_estimate_is_unbounded_and_not_remembered():
    """BrakingStiffness: a NaN or infinite estimate (or standard deviation) gives inf, and the
    memory of the last second keeps only the finite estimates around it."""
    bs = BrakingStiffness(0.0, 1.5, 1.0, DT, std_max_n_per_m=150.0)
    assert bs.step(200.0, 10.0) == pytest.approx(215.0)
    assert math.isinf(bs.step(math.nan, 10.0))
    assert math.isinf(bs.step(300.0, math.nan))
    assert bs.step(100.0, 0.0) == pytest.approx(200.0)  # the memory: 200 N/m a tick ago
