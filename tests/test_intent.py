import numpy as np
import pytest

from dancempc.config import AdmittanceConfig, ForceMapConfig, GateConfig
from dancempc.intent import Admittance, ForceMap, IntentGate


def test_force_map_eq12():
    """Eq. (12) on a hand-computed case, its saturation and its axis signs."""
    fm = ForceMap(ForceMapConfig(force_max_n=60.0, theta_c_rad=0.05, theta_max_rad=0.2))
    f = fm.force_body(np.array([0.0, 0.05, 0.0]))
    assert f[0] == pytest.approx(60.0 * (1 - np.exp(-1.0)), rel=1e-12)
    assert f[1] == 0.0
    # roll positive tilts the top to -y: the force is along -y
    assert fm.force_body(np.array([0.05, 0.0, 0.0]))[1] == pytest.approx(-f[0], rel=1e-12)
    # clipped at theta_max
    big = fm.force_body(np.array([0.0, 1.0, 0.0]))[0]
    assert big == pytest.approx(60.0 * (1 - np.exp(-0.2 / 0.05)), rel=1e-12)
    assert fm.force_body(np.array([0.0, -1.0, 0.0]))[0] == pytest.approx(-big)


def test_gate_ignores_short_force_at_rest():
    """At rest, a force shorter than the static dwell is never accepted."""
    gate = IntentGate(GateConfig(dwell_static_s=0.3))
    dt = 0.02
    for k in range(100):
        f = np.array([20.0, 0.0, 0.0]) if k < 10 else np.zeros(3)  # 0.2 s tap
        accepted, active = gate.update(f, 0.0, dt)
        assert not active.any()
        assert np.all(accepted == 0.0)


def test_gate_accepts_after_dwell_and_releases_with_hysteresis():
    """A lasting force is accepted after the dwell and released below the off-threshold."""
    gate = IntentGate(GateConfig(dwell_moving_s=0.1, on_force_n=4.0, off_force_n=2.0))
    dt = 0.02
    states = []
    for k in range(30):
        f = 5.0 if k < 15 else 3.0 if k < 20 else 1.0
        _, active = gate.update(np.array([f, 0.0, 0.0]), 0.2, dt)
        states.append(active[0])
    assert not any(states[:4])
    assert all(states[5:20])  # 3 N is between the thresholds: stays active
    assert not any(states[20:])


def test_gate_twist_dwell_longer_while_moving():
    """While stepping, a twist needs the longer twist dwell; x needs the short one."""
    gate = IntentGate(GateConfig(dwell_moving_s=0.1, dwell_twist_s=0.5))
    dt = 0.02
    f = np.array([10.0, 0.0, 2.0])
    first = {}
    for k in range(40):
        _, active = gate.update(f, 0.3, dt)
        for axis in (0, 2):
            if active[axis] and axis not in first:
                first[axis] = (k + 1) * dt
    assert first[0] == pytest.approx(0.1, abs=dt)
    assert first[2] == pytest.approx(0.5, abs=dt)


def test_admittance_exact_discretisation():
    """The discrete admittance equals the continuous solution v(t) = F/D (1 - exp(-D t / M))."""
    cfg = AdmittanceConfig(mass_kg=20.0, damping_ns_per_m=100.0)
    adm = Admittance(cfg, 0.02)
    f = np.array([30.0, -10.0, 0.0])
    for _ in range(25):
        v = adm.step(f)
    t = 0.5
    expected = f[:2] / 100.0 * (1 - np.exp(-100.0 * t / 20.0))
    np.testing.assert_allclose(v[:2], expected, rtol=1e-12)
    np.testing.assert_allclose(adm.steady_velocity(f)[:2], f[:2] / 100.0)
