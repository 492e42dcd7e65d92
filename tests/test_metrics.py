"""Each metric on a hand-computed case."""

import numpy as np
import pytest

from dancempc import metrics as m


def test_force_rms_peak_impulse():
    fx = np.array([3.0, 0.0, 0.0, 0.0])
    fy = np.array([4.0, 0.0, 2.0, 0.0])
    assert m.force_rms(fx, fy) == pytest.approx(np.sqrt((25 + 4) / 4))
    assert m.force_peak(fx, fy) == pytest.approx(5.0)
    assert m.impulse(fx, fy, 0.5) == pytest.approx(3.5)


def test_effort():
    # F = (10, 0) N, v = (0.2, 1.0) m/s: power 2 W for 3 ticks of 0.1 s
    f = np.full(3, 10.0)
    assert m.effort(f, np.zeros(3), np.full(3, 0.2), np.ones(3), 0.1) == pytest.approx(0.6)
    # opposite sign power still counts as effort
    assert m.effort(-f, np.zeros(3), np.full(3, 0.2), np.ones(3), 0.1) == pytest.approx(0.6)


def test_tracking():
    x = np.array([0.0, 1.0, 2.0])
    y = np.array([0.0, 0.0, 0.0])
    xd = np.array([0.0, 1.0, 2.0])
    yd = np.array([0.0, 0.3, 0.4])
    assert m.track_rms(x, y, xd, yd) == pytest.approx(np.sqrt((0.09 + 0.16) / 3))
    assert m.track_rms(x, y, xd, yd, np.array([True, False, False])) == 0.0
    assert m.track_final(x, y, xd, yd) == pytest.approx(0.4)


def test_compliance():
    # 1 N s of impulse along +x; the robot yields 0.02 m along +x
    dev_x = np.array([0.0, 0.01, 0.02, 0.02])
    f = np.array([10.0, 10.0, 0.0, 0.0])
    value = m.compliance(dev_x, np.zeros(4), f, np.zeros(4), 0.05)
    assert value == pytest.approx(0.02 / 1.0)


def test_limit_violation_ticks():
    speed = np.array([0.5, 1.0, 1.0 + 1e-7, 1.2])
    acc = np.array([2.0, 0.1, 0.1, 0.1])
    assert m.limit_violation_ticks(speed, acc) == 2


def test_jerk():
    dt = 0.1
    t = np.arange(10) * dt
    vx = 0.5 * 3.0 * t**2  # a = 3 t, jerk = 3
    assert m.jerk_rms(vx, np.zeros(10), dt) == pytest.approx(3.0)


def test_beat_lags():
    t = np.arange(0, 4.01, 0.5)
    x = np.zeros_like(t)
    xd = np.zeros_like(t)
    x[t == 2.0] = -0.1  # 10 cm behind at the first beat, on time at the second
    lags = m.beat_lags(
        t, x, np.zeros_like(t), xd, np.zeros_like(t), np.array([2.0, 4.0]), np.array([0.2, 0.2])
    )
    np.testing.assert_allclose(lags, [0.5, 0.0])


def test_solve_time_stats():
    s = np.arange(1, 101) * 1e-6
    med, p99, worst = m.solve_time_stats(s)
    assert med == pytest.approx(50.5e-6)
    assert p99 == pytest.approx(np.percentile(s, 99))
    assert worst == pytest.approx(100e-6)


def test_registry_names_every_key_of_compute_once():
    """The metric registry and ``metrics.compute`` name the same keys, each once."""
    from dancempc import metrics
    from tests.conftest import cached_run

    keys = list(metrics.compute(cached_run("ccl_push", (("plant.kind", "linear"),))))
    assert len(set(metrics.METRIC_NAMES)) == len(metrics.METRIC_NAMES)
    assert sorted(keys) == sorted(metrics.METRIC_NAMES)
    assert all(m.unit and m.description for m in metrics.METRICS)


def test_port_energy_min_by_hand():
    """Power +2 W for 1 s then -3 W for 1 s at dt = 0.5: E = 1, 2, 0.5, -1 -> min -1 J."""
    from dancempc.metrics import port_energy_min

    fx = np.array([2.0, 2.0, -3.0, -3.0])
    ones, zeros = np.ones(4), np.zeros(4)
    assert port_energy_min(fx, zeros, zeros, ones, zeros, zeros, 0.5) == pytest.approx(-1.0)
    # Pure pushing along the motion never goes below zero.
    assert port_energy_min(ones, zeros, zeros, ones, zeros, zeros, 0.5) == 0.0
    # The torque channel counts: tau = -1 N m at omega = 1 rad/s for 2 s -> -2 J.
    assert port_energy_min(zeros, zeros, -ones, zeros, zeros, ones, 0.5) == pytest.approx(-2.0)


def test_port_energy_is_frame_invariant():
    """Rotating forces and velocities together leaves the port energy unchanged (1e-12)."""
    from dancempc.metrics import port_energy_min

    rng = np.random.default_rng(3)
    f, v = rng.normal(size=(2, 50)), rng.normal(size=(2, 50))
    tz, om = rng.normal(size=50), rng.normal(size=50)
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s], [s, c]])
    fr, vr = rot @ f, rot @ v
    a = port_energy_min(f[0], f[1], tz, v[0], v[1], om, 0.02)
    b = port_energy_min(fr[0], fr[1], tz, vr[0], vr[1], om, 0.02)
    assert a == pytest.approx(b, abs=1e-12)
