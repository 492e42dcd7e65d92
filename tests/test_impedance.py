"""The partner-impedance estimator (issue 19): a Kalman filter on handle force vs base motion.

Synthetic partners of known stiffness K and damping D hold the handle while moving along a circle
(radius 1 m, 0.5 m/s); the robot follows them 0.2 s behind with a few centimetres of its own
motion on top (three sines, 0.7-2.9 Hz), and the force is ``K (p_h - p) + D (v_h - v)`` plus white
noise. Tolerances are stated per test.
"""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from dancempc.following import ImpedanceEstimator

DT = 0.02


def synthetic(
    k, d, duration_s=8.0, noise_n=0.5, seed=0, excitation_m=0.02, k_after=None, mass_kg=0.0
):
    """(t, F, p, v): a circling partner, a robot 0.2 s behind with excitation; world frame."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, DT)
    radius, speed, lag = 1.0, 0.5, 0.2
    w = speed / radius

    def circle(tt):
        pos = np.c_[radius * np.sin(w * tt), radius * (1.0 - np.cos(w * tt))]
        vel = np.c_[speed * np.cos(w * tt), speed * np.sin(w * tt)]
        return pos, vel

    p_h, v_h = circle(t)
    p, v = circle(t - lag)
    for freq, amp, phase in ((0.7, 1.0, 0.3), (1.3, 0.7, 1.1), (2.9, 0.4, 2.0)):
        om = 2.0 * math.pi * freq
        a = excitation_m * amp
        p[:, 0] += a * np.sin(om * t + phase)
        v[:, 0] += a * om * np.cos(om * t + phase)
        p[:, 1] += a * np.cos(om * t + 2.0 * phase)
        v[:, 1] -= a * om * np.sin(om * t + 2.0 * phase)
    stiff = np.full(t.size, float(k))
    if k_after is not None:
        stiff[t >= duration_s / 2.0] = k_after
    force = stiff[:, None] * (p_h - p) + d * (v_h - v) + noise_n * rng.standard_normal((t.size, 2))
    accel = np.gradient(v, DT, axis=0)
    force -= mass_kg * accel  # what a torso spring measures as the base accelerates
    run.accel = accel  # the base's acceleration, for run()
    return t, force, p, v


def run(estimator, force, p, v, accel=None):
    """Feed the samples; the acceleration is the base's (default: the last synthetic()'s)."""
    a = run.accel if accel is None else accel
    return [estimator.step(force[i], p[i], v[i], DT, a[i]) for i in range(len(force))]


@settings(max_examples=25, deadline=None)
@given(
    k=st.floats(min_value=30.0, max_value=2000.0),
    d=st.floats(min_value=2.0, max_value=80.0),
    seed=st.integers(min_value=0, max_value=2**16),
)
@example(k=30.0, d=2.0, seed=1485).via("the counterexample that set the absolute term")
def test_converges_to_the_partners_impedance(k, d, seed):
    """Constant K, D (no forgetting), 8 s, 0.5 N noise: K within 10 % + 25 N/m, D within 5 % +
    1 N s/m.

    The absolute 25 N/m is the resolution the data allow: the robot's own motion, which is what
    separates K from D, is 2 cm, and 0.5 N of noise on a 2 cm displacement is 25 N/m. Soft,
    barely damped partners come closest to it (K = 30, D = 2 N s/m: up to 14 N/m off over 12
    seeds; K = 200, D = 2: 21 N/m), so a bare 10 % fails there (found by hypothesis).
    """
    _, force, p, v = synthetic(k, d, seed=seed)
    est = run(ImpedanceEstimator(forgetting_time_s=math.inf), force, p, v)[-1]
    assert abs(est.stiffness_n_per_m - k) <= 0.10 * k + 25.0
    assert abs(est.damping_ns_per_m - d) <= 0.05 * d + 1.0


@pytest.mark.parametrize("k", [80.0, 400.0, 1500.0])
def test_apparent_mass(k):
    """A force that holds an inertial part (-M a, M = 10 kg): with ``estimate_mass`` K is within
    30 % and M within 3 kg; without it K is further off (the inertia reads as a stiffness)."""
    _, force, p, v = synthetic(k, 20.0, mass_kg=10.0, duration_s=12.0)
    with_mass = run(ImpedanceEstimator(forgetting_time_s=math.inf, estimate_mass=True), force, p, v)
    without = run(ImpedanceEstimator(forgetting_time_s=math.inf), force, p, v)
    assert with_mass[-1].stiffness_n_per_m == pytest.approx(k, rel=0.30)
    assert abs(with_mass[-1].mass_kg - 10.0) <= 3.0
    assert without[-1].mass_kg == 0.0
    assert abs(without[-1].stiffness_n_per_m - k) > abs(with_mass[-1].stiffness_n_per_m - k)


def test_sensor_delay():
    """A force sensor 0.12 s late (6 ticks): with ``delay_s`` matching it K is within 10 % and D
    within 5 % + 1 N s/m; without it D reads about K times the delay too low (here clipped)."""
    _, force, p, v = synthetic(300.0, 30.0)
    late = np.vstack([np.repeat(force[:1], 6, axis=0), force[:-6]])
    matched = run(ImpedanceEstimator(forgetting_time_s=math.inf, delay_s=0.12), late, p, v)[-1]
    naive = run(ImpedanceEstimator(forgetting_time_s=math.inf), late, p, v)[-1]
    assert matched.stiffness_n_per_m == pytest.approx(300.0, rel=0.10)
    assert abs(matched.damping_ns_per_m - 30.0) <= 0.05 * 30.0 + 1.0
    assert naive.damping_ns_per_m < 30.0 - 0.5 * 300.0 * 0.12


def test_acceleration_from_the_velocity_by_default():
    """Without an acceleration given, the change of velocity per tick is used (no mass here):
    K within 10 %, D within 5 % + 1 N s/m, M below 1 kg."""
    _, force, p, v = synthetic(400.0, 30.0)
    est = ImpedanceEstimator(forgetting_time_s=math.inf)
    for i in range(len(force)):
        e = est.step(force[i], p[i], v[i], DT)
    assert e.stiffness_n_per_m == pytest.approx(400.0, rel=0.10)
    assert abs(e.damping_ns_per_m - 30.0) <= 0.05 * 30.0 + 1.0
    assert e.mass_kg <= 1.0


@settings(max_examples=20, deadline=None)
@given(
    k=st.floats(min_value=30.0, max_value=2000.0),
    d=st.floats(min_value=2.0, max_value=80.0),
    angle=st.floats(min_value=-math.pi, max_value=math.pi),
    shift=st.tuples(*[st.floats(min_value=-20.0, max_value=20.0)] * 2),
)
def test_invariant_under_a_rigid_motion_of_the_world(k, d, angle, shift):
    """Rotating and translating the world (forces, positions, velocities) leaves K and D (and the
    force's size) unchanged: 1e-6 relative."""
    _, force, p, v = synthetic(k, d, duration_s=3.0, mass_kg=5.0)
    make = lambda: ImpedanceEstimator(estimate_mass=True, delay_s=0.04)  # noqa: E731
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    accel = run.accel
    a = run(make(), force, p, v)[-1]
    b = run(make(), force @ rot.T, p @ rot.T + np.array(shift), v @ rot.T, accel @ rot.T)[-1]
    assert b.stiffness_n_per_m == pytest.approx(a.stiffness_n_per_m, rel=1e-6, abs=1e-6)
    assert b.damping_ns_per_m == pytest.approx(a.damping_ns_per_m, rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(b.force_n, rot @ a.force_n, rtol=1e-6, atol=1e-6)


def test_agrees_with_batch_least_squares():
    """Without forgetting and with (almost) no partner noise the filter is recursive least
    squares: its final state equals the batch solution of the same model, prior included (the
    projection onto K, D, M >= 0 is never active here)
    (``c(t) = c0 + g0 t + h0 t^2 / 2 - K (p(t) - p(0))``, constant K, D), to 1e-6 relative."""
    _, force, p, v = synthetic(400.0, 30.0, duration_s=2.0, mass_kg=5.0)
    est = ImpedanceEstimator(
        forgetting_time_s=math.inf, partner_jerk_n_per_s3=1e-9, estimate_mass=True
    )
    run(est, force, p, v)
    f_step, _ = est.transition(DT)
    x0 = np.zeros(9)
    x0[:3] = est.prior
    x0[3:5] = force[0] + est.prior[1] * v[0] + est.prior[2] * run.accel[0]
    p0 = np.diag([*(est.prior**2), *([1e4] * 6)])
    info = np.linalg.inv(p0)
    vec = info @ x0
    prop = np.eye(9)
    r_inv = 1.0 / est.force_noise_n**2
    for i in range(len(force)):
        step = f_step.copy()
        step[3:5, 0] = -(p[i] - p[max(i - 1, 0)])  # c loses K times the robot's displacement
        prop = step @ prop
        h = np.zeros((2, 9))
        h[:, 1] = -v[i]
        h[:, 2] = -run.accel[i]
        h[0, 3] = h[1, 4] = 1.0
        a = h @ prop
        info += r_inv * a.T @ a
        vec += r_inv * a.T @ force[i]
    batch = prop @ np.linalg.solve(info, vec)
    np.testing.assert_allclose(est.state, batch, rtol=1e-6, atol=1e-6)


def test_forgetting_tracks_a_change_of_hold():
    """K steps 150 -> 1500 N/m at 5 s. With 2 s forgetting the estimate is within 15 % of 1500
    from 2 s after the step on; without forgetting it is still more than 30 % off at the end."""
    _, force, p, v = synthetic(150.0, 20.0, duration_s=10.0, k_after=1500.0)
    quick = run(ImpedanceEstimator(forgetting_time_s=2.0), force, p, v)
    stubborn = run(ImpedanceEstimator(forgetting_time_s=math.inf), force, p, v)[-1]
    for e in quick[350:]:
        assert e.stiffness_n_per_m == pytest.approx(1500.0, rel=0.15)
    assert abs(stubborn.stiffness_n_per_m - 1500.0) > 0.3 * 1500.0


def test_no_excitation_no_wind_up():
    """A robot that only moves with the partner (no motion of its own relative to the partner's
    smooth path) gives no information on K: its variance grows at most to the prior's and the
    estimate stays finite and bounded."""
    _, force, p, v = synthetic(300.0, 20.0, duration_s=20.0, excitation_m=0.0, noise_n=0.2)
    est = ImpedanceEstimator(forgetting_time_s=1.0)
    for e in run(est, force, p, v):
        assert e.stiffness_std_n_per_m <= max(e.stiffness_n_per_m, 150.0) + 1e-9
        assert 0.0 <= e.stiffness_n_per_m <= est.stiffness_max_n_per_m


def test_predicted_force_matches_the_partner():
    """After convergence, the force 0.2 s ahead predicted from the robot's planned motion (here
    its true motion) is within 10 % + 1 N of the true force."""
    t, force, p, v = synthetic(600.0, 30.0, duration_s=6.0, noise_n=0.0)
    est = ImpedanceEstimator(forgetting_time_s=math.inf)
    n = len(t) - 10
    e = run(est, force[:n], p[:n], v[:n])[-1]
    ahead = np.arange(1, 11)
    pred = e.predict_force(p[n - 1 + ahead] - p[n - 1], v[n - 1 + ahead] - v[n - 1], ahead * DT)
    true = force[n - 1 + ahead]
    err = np.linalg.norm(pred - true, axis=1)
    assert np.all(err <= 0.1 * np.linalg.norm(true, axis=1) + 1.0)


def test_non_finite_samples_are_skipped():
    _, force, p, v = synthetic(300.0, 20.0, duration_s=2.0)
    est = ImpedanceEstimator(forgetting_time_s=math.inf)
    before = run(est, force, p, v)[-1]
    after = est.step(np.array([np.nan, 1.0]), p[-1], v[-1], DT)
    assert after.stiffness_n_per_m == before.stiffness_n_per_m
    assert np.all(np.isfinite(after.force_n))
    # a first sample that is not finite sets nothing
    fresh = ImpedanceEstimator()
    assert fresh.step(np.full(2, np.nan), p[0], v[0], DT).stiffness_n_per_m == 150.0


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="force_noise_n"):
        ImpedanceEstimator(force_noise_n=0.0)
    with pytest.raises(ValueError, match="forgetting_time_s"):
        ImpedanceEstimator(forgetting_time_s=float("nan"))
    with pytest.raises(ValueError, match="dt_s"):
        ImpedanceEstimator().step(np.zeros(2), np.zeros(2), np.zeros(2), 0.0)


def test_partner_hand_is_found():
    """Converged on a partner circling ahead of the robot (exact data, 0.12 s sensor delay), the
    estimated hand is within 1 cm + 10 % of the true offset p_h - p and the partner's velocity
    within 0.05 m/s + 10 %."""
    k, d = 400.0, 30.0
    t, force, p, v = synthetic(k, d, duration_s=6.0, noise_n=0.0)
    late = np.vstack([np.repeat(force[:1], 6, axis=0), force[:-6]])
    est = ImpedanceEstimator(forgetting_time_s=math.inf, delay_s=0.12)
    run(est, late, p, v)
    offset, v_h = est.partner_hand(p[-1], v[-1])
    w, tt = 0.5, t[-1]
    true_p = np.array([math.sin(w * tt), 1.0 - math.cos(w * tt)])
    true_v = 0.5 * np.array([math.cos(w * tt), math.sin(w * tt)])
    true_offset = true_p - p[-1]
    assert np.linalg.norm(offset - true_offset) <= 0.01 + 0.1 * np.linalg.norm(true_offset)
    assert np.linalg.norm(v_h - true_v) <= 0.05 + 0.1 * 0.5
    assert ImpedanceEstimator().partner_hand(p[0], v[0]) is None
