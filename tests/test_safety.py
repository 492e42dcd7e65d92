"""The safety supervisor, tick by tick (no plant): each rule of dancempc.safety on its own."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import DriveConfig, SafetyConfig
from dancempc.robot.drive import Drive
from dancempc.safety import (
    REASONS,
    SafetyInput,
    SafetySupervisor,
    intervention_count,
    parse_state,
    stop_count,
)

DT = 0.02
TOL = 1e-9
"""Relative tolerance on a limit: the supervisor applies limits with a 1e-9 margin."""


def make(drive_kind: str = "omni3", **safety: object) -> tuple[SafetySupervisor, Drive]:
    drive = Drive(DriveConfig(kind=drive_kind))  # type: ignore[arg-type]
    return SafetySupervisor(SafetyConfig(**safety), drive, DT), drive  # type: ignore[arg-type]


def ratios(drive: Drive, wheel: np.ndarray, wheel_prev: np.ndarray) -> tuple[float, float]:
    speed = float(np.max(np.abs(wheel))) / drive.wheel_speed_limit_radps
    accel = float(np.max(np.abs(wheel - wheel_prev))) / (drive.wheel_accel_limit_radps2 * DT)
    return speed, accel


def step(sup: SafetySupervisor, *args: object, **kwargs: object):
    """One supervisor tick, its input given as SafetyInput's fields."""
    return sup.step(SafetyInput(*args, **kwargs))  # type: ignore[arg-type]


def tick(sup: SafetySupervisor, *args: object, samples: int = 4, **kwargs: object):
    """One control tick with ``samples`` healthy IMU samples observed before it."""
    for _ in range(samples):
        sup.observe_sample(0)
    return step(sup, *args, **kwargs)


def ramp_to(sup: SafetySupervisor, cmd: np.ndarray, t0: float, n: int = 60) -> float:
    """Step a fresh command ``n`` ticks from ``t0``; return the next tick's time."""
    t = t0
    for _ in range(n):
        tick(sup, t, 0.0, cmd)
        t += DT
    return t


def test_a_fresh_command_within_every_limit_passes_unchanged():
    """After start-up, a small fresh command reaches the drive exactly as commanded."""
    sup, _ = make()
    cmd = np.array([0.1, 0.05, 0.2])
    t = ramp_to(sup, cmd, 0.0, 40)
    decision = tick(sup, t, 0.0, cmd)
    np.testing.assert_allclose(decision.cmd_world, cmd, rtol=0, atol=1e-12)
    assert decision.state == "normal"


def test_startup_is_at_reduced_speed():
    """In the first startup_reduced_s the body speed is limited to 0.25 m/s, direction kept."""
    sup, _ = make(startup_reduced_s=10.0)
    cmd = np.array([0.6, 0.8, 0.0])  # 1 m/s
    decision = None
    for k in range(100):
        decision = tick(sup, k * DT, 0.0, cmd)
    assert decision is not None
    assert decision.mode == "reduced" and "startup" in decision.reasons
    assert math.hypot(*decision.cmd_world[:2]) == pytest.approx(0.25, rel=1e-6)
    np.testing.assert_allclose(decision.cmd_world[:2] / 0.25, [0.6, 0.8], atol=1e-6)


@pytest.mark.parametrize("kind", ["omni3", "mecanum4", "differential"])
def test_wheel_speed_limit_scales_the_whole_vector(kind):
    """A command beyond the wheel speed limit is scaled as a whole: its direction is kept."""
    sup, drive = make(
        kind, speed_limit_mps=100.0, yaw_rate_limit_radps=100.0, startup_reduced_s=0.0
    )
    cmd = np.array([3.0, 0.0 if kind == "differential" else -2.0, 4.0])
    wheel_prev = np.zeros(drive.n_wheels)
    decision = None
    for k in range(200):
        decision = tick(sup, k * DT, 0.4, cmd)
        speed, accel = ratios(drive, decision.wheel_cmd_radps, wheel_prev)
        assert speed <= 1.0 + TOL and accel <= 1.0 + TOL
        wheel_prev = decision.wheel_cmd_radps
    assert decision is not None
    wanted = drive.jacobian_world(0.4) @ cmd
    got = decision.wheel_cmd_radps
    assert float(np.max(np.abs(got))) == pytest.approx(drive.wheel_speed_limit_radps, rel=1e-6)
    np.testing.assert_allclose(
        got / np.linalg.norm(got), wanted / np.linalg.norm(wanted), atol=1e-9
    )
    assert "wheel_speed" in decision.reasons


def test_a_step_command_is_limited_to_the_wheel_acceleration():
    """A step of the command reaches the drive as a ramp at the wheel acceleration limit."""
    sup, drive = make(startup_reduced_s=0.0)
    prev = np.zeros(drive.n_wheels)
    for k in range(5):
        decision = tick(sup, k * DT, 0.0, np.array([0.7, 0.0, 0.0]))
        _, accel = ratios(drive, decision.wheel_cmd_radps, prev)
        assert accel == pytest.approx(1.0, abs=1e-6)
        assert "wheel_accel" in decision.reasons
        prev = decision.wheel_cmd_radps


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, "garbage", None, [1.0, 2.0]])
def test_a_non_finite_command_never_reaches_the_drive(bad):
    """NaN, inf or malformed commands are replaced; the output is finite and within limits."""
    sup, drive = make()
    t = ramp_to(sup, np.array([0.2, 0.0, 0.0]), 0.0, 40)
    held = sup.wheel_prev_radps
    cmd = np.array([bad, 0.0, 0.0], dtype=object) if bad in (np.nan, np.inf, -np.inf) else bad
    decision = tick(sup, t, 0.0, cmd, status="none")
    assert np.all(np.isfinite(decision.cmd_world))
    assert "nonfinite_command" in decision.reasons
    np.testing.assert_allclose(decision.wheel_cmd_radps, held, atol=1e-12)  # held this tick


def test_solver_failure_bounded_at_once_then_max_deceleration_after_three_ticks():
    """A failed solve gives a bounded command in the same tick; from the 4th failed tick on
    the wheel speeds fall by exactly the acceleration limit per tick, direction kept."""
    sup, drive = make()
    t = ramp_to(sup, np.array([0.25, 0.1, 0.3]), 0.0, 60)
    prev = sup.wheel_prev_radps
    a_step = drive.wheel_accel_limit_radps2 * DT
    for k in range(30):
        decision = tick(sup, t + k * DT, 0.0, np.full(3, np.nan), status="primal_infeasible")
        wheel = decision.wheel_cmd_radps
        speed, accel = ratios(drive, wheel, prev)
        assert np.all(np.isfinite(decision.cmd_world))
        assert speed <= 1.0 + TOL and accel <= 1.0 + TOL
        if k < 3:
            assert decision.mode != "stop"
            np.testing.assert_allclose(wheel, prev, atol=1e-12)  # held
        else:
            assert decision.mode == "stop" and "solver_fault" in decision.reasons
            expected = max(float(np.max(np.abs(prev))) - a_step, 0.0)
            assert float(np.max(np.abs(wheel))) == pytest.approx(expected, abs=1e-9)
            if expected > 0.0:
                np.testing.assert_allclose(
                    wheel / np.max(np.abs(wheel)), prev / np.max(np.abs(prev)), atol=1e-9
                )
        prev = wheel
    assert np.all(prev == 0.0)
    assert sup.stops == 1


def test_the_corrector_fallback_command_is_used_while_it_lasts():
    """A finite fallback command (the MPC's shifted plan) drives, bounded, for 3 ticks."""
    sup, _ = make()
    t = ramp_to(sup, np.array([0.2, 0.0, 0.0]), 0.0, 40)
    decision = tick(
        sup, t, 0.0, np.array([0.19, 0.0, 0.0]), status="solved", fallback="shifted_plan"
    )
    np.testing.assert_allclose(decision.cmd_world, [0.19, 0.0, 0.0], atol=1e-12)
    assert "stale_command" in decision.reasons and decision.mode == "normal"


def test_watchdog_brakes_after_five_ticks_without_a_fresh_command():
    """With the solver rule relaxed, the watchdog brakes after 5 stale ticks (100 ms)."""
    sup, _ = make(solver_fault_s=1.0)
    t = ramp_to(sup, np.array([0.2, 0.0, 0.0]), 0.0, 40)
    modes = [tick(sup, t + k * DT, 0.0, np.full(3, np.nan)).mode for k in range(8)]
    assert modes[:5] == ["normal"] * 5
    assert modes[5:] == ["stop"] * 3


def test_fresh_commands_after_a_brake_resume_at_reduced_speed():
    """When fresh commands return after a brake, the speed is reduced for reduced_after_stop_s."""
    sup, _ = make()
    t = ramp_to(sup, np.array([0.2, 0.0, 0.0]), 0.0, 40)
    for _ in range(10):
        tick(sup, t, 0.0, np.full(3, np.nan), status="max_iter")
        t += DT
    decision = tick(sup, t, 0.0, np.array([0.6, 0.0, 0.0]))
    assert decision.mode == "reduced" and "after_stop" in decision.reasons
    t = ramp_to(sup, np.array([0.6, 0.0, 0.0]), t + DT, int(2.0 / DT) + 2)
    assert tick(sup, t, 0.0, np.array([0.6, 0.0, 0.0])).mode == "normal"


def test_transient_force_stops_at_once():
    """An estimated force above 280 N stops the robot in the same tick."""
    sup, _ = make(transient_lookahead_s=0.0)
    t = ramp_to(sup, np.array([0.2, 0.0, 0.0]), 0.0, 40)
    ok = tick(sup, t, 0.0, np.array([0.2, 0.0, 0.0]), force_body=(279.0, 0.0, 0.0))
    assert ok.mode == "normal"
    stop = tick(sup, t + DT, 0.0, np.array([0.2, 0.0, 0.0]), force_body=(200.0, 200.0, 0.0))
    assert stop.mode == "stop" and "force_transient" in stop.reasons


def test_a_fast_rising_force_trips_the_transient_limit_early():
    """A force rising 500 N/s stops the robot when it is 50 N (0.1 s x 500 N/s) short of 280 N."""
    sup, _ = make()
    t = ramp_to(sup, np.array([0.2, 0.0, 0.0]), 0.0, 40)
    first_stop = None
    for k in range(40):
        force = 10.0 * (k + 1)
        d = tick(sup, t + k * DT, 0.0, np.array([0.2, 0.0, 0.0]), force_body=(force, 0.0, 0.0))
        if d.mode == "stop" and first_stop is None:
            first_stop = force
    assert first_stop == 240.0


def _first_stop_force(rate_hz: int, force_at, seconds: float = 2.0) -> float | None:
    """The force at the first stop of a supervisor at ``rate_hz`` fed ``force_at(k, t)``."""
    dt = 1.0 / rate_hz
    sup = SafetySupervisor(SafetyConfig(), Drive(DriveConfig()), dt)
    cmd = np.zeros(3)
    for k in range(int(round(seconds * rate_hz))):
        t = k * dt
        force = force_at(k, t)
        if tick(sup, t, 0.0, cmd, force_body=(force, 0.0, 0.0)).mode == "stop":
            return force
    return None


@settings(max_examples=12, deadline=None)
@given(rate_hz=st.one_of(st.sampled_from([25, 50, 100, 200, 500, 1000]), st.integers(20, 1000)))
def test_the_transient_lookahead_does_not_depend_on_the_control_rate(rate_hz: int) -> None:
    """The force's rate is taken over ``transient_rate_window_s``, not over one tick.

    A 30 N push whose estimate starts with a dead-band step (4.8 N: 0.004 rad x ~1200 N/rad) and
    dithers by +-2 N from tick to tick (sensor noise through the dead-band) never stops the robot,
    at any control rate; a shove rising at 2000 N/s stops it at every rate before the estimate
    reaches 200 N (at most 80 N, where 0.1 s x 2000 N/s reaches 280 N, plus one rate window and
    one tick at 2000 N/s; 25 Hz: 160 N), so the lookahead still works. Before: the rate was a
    one-tick difference, 4.8 N / 1 ms = 4800 N/s at 1 kHz, predicting 480 N: a stop.
    """

    def push(k: int, t: float) -> float:
        if t < 0.6:
            return 0.0
        return 4.8 + 30.0 * min(1.0, (t - 0.6) / 0.3) + (2.0 if k % 2 else -2.0)

    assert _first_stop_force(rate_hz, push) is None
    first = _first_stop_force(rate_hz, lambda k, t: max(0.0, 2000.0 * (t - 0.6)))
    assert first is not None and first <= 200.0


def test_quasi_static_force_stops_after_half_a_second():
    """Above 0.8 x 140 N for more than 0.5 s stops; for 0.5 s or less it does not."""
    sup, _ = make(transient_lookahead_s=0.0)
    t = ramp_to(sup, np.array([0.1, 0.0, 0.0]), 0.0, 40)
    modes = []
    for k in range(30):
        d = tick(sup, t + k * DT, 0.0, np.array([0.1, 0.0, 0.0]), force_body=(113.0, 0.0, 0.0))
        modes.append(d.mode)
    assert modes[:25] == ["normal"] * 25  # 25 ticks = 0.5 s
    assert modes[25] == "stop"
    sup2, _ = make(transient_lookahead_s=0.0)
    t = ramp_to(sup2, np.array([0.1, 0.0, 0.0]), 0.0, 40)
    for k in range(200):
        d = tick(sup2, t + k * DT, 0.0, np.array([0.1, 0.0, 0.0]), force_body=(111.0, 0.0, 0.0))
        assert d.mode == "normal"


def test_a_force_stop_holds_until_the_force_is_released():
    """A force stop is latched; it releases restart_hold_s after the force falls below 20 N."""
    sup, _ = make(transient_lookahead_s=0.0)
    t = ramp_to(sup, np.array([0.2, 0.0, 0.0]), 0.0, 40)
    cmd = np.array([0.2, 0.0, 0.0])
    tick(sup, t, 0.0, cmd, force_body=(300.0, 0.0, 0.0))
    for k in range(1, 100):
        assert tick(sup, t + k * DT, 0.0, cmd, force_body=(30.0, 0.0, 0.0)).mode == "stop"
    t += 100 * DT
    modes = [tick(sup, t + k * DT, 0.0, cmd).mode for k in range(60)]
    assert modes[:50] == ["stop"] * 50  # restart_hold_s = 1.0 s
    assert set(modes[51:]) == {"reduced"}


def test_estimator_fault_reduces_speed_and_stops_if_it_lasts():
    """An unhealthy estimator reduces the speed at once and stops the robot after 1 s."""
    sup, _ = make()
    t = ramp_to(sup, np.array([0.6, 0.0, 0.0]), 0.0, 60)
    modes = []
    for k in range(60):
        d = tick(sup, t + k * DT, 0.0, np.array([0.6, 0.0, 0.0]), estimator_healthy=False)
        modes.append(d.mode)
        assert "estimator_fault" in d.reasons
    assert modes[:50] == ["reduced"] * 50
    assert modes[50:] == ["stop"] * 10


def test_no_samples_for_longer_than_the_timeout_is_a_fault():
    """Samples arriving keep the estimator healthy; none for > 0.1 s is a fault."""
    sup, _ = make()
    cmd = np.array([0.1, 0.0, 0.0])
    for k in range(40):
        for _ in range(4):
            sup.observe_sample(0)
        assert "estimator_fault" not in step(sup, k * DT, 0.0, cmd).reasons
    faults = [("estimator_fault" in step(sup, (40 + k) * DT, 0.0, cmd).reasons) for k in range(8)]
    assert faults == [False] * 5 + [True] * 3  # 0.1 s = 5 ticks without a sample


def test_nan_and_saturated_samples_are_not_usable():
    """NaN samples count as missing; a saturated sample is a fault at once."""
    sup, _ = make()
    cmd = np.array([0.1, 0.0, 0.0])
    for k in range(6):
        sup.observe_sample(2)  # NAN
        d = step(sup, k * DT, 0.0, cmd)
    assert "estimator_fault" in d.reasons
    sup2, _ = make()
    sup2.observe_sample(0)
    sup2.observe_sample(4)  # SATURATED
    assert "estimator_fault" in step(sup2, 0.0, 0.0, cmd).reasons


def test_implausible_bias_or_tilt_is_a_fault():
    """A gyro bias estimate above 0.05 rad/s or a torso angle above 0.35 rad is a fault."""
    sup, _ = make()
    cmd = np.zeros(3)
    sup.observe_sample(0)
    assert "estimator_fault" in step(sup, 0.0, 0.0, cmd, bias_radps=[0.06, 0.0]).reasons
    sup2, _ = make()
    sup2.observe_sample(0)
    assert "estimator_fault" in step(sup2, 0.0, 0.0, cmd, torso_rad=[0.0, 0.4, 0.0]).reasons
    sup3, _ = make()
    sup3.observe_sample(0)
    assert (
        "estimator_fault"
        not in step(
            sup3, 0.0, 0.0, cmd, bias_radps=[0.01, -0.01], torso_rad=[0.01, 0.1, -0.05]
        ).reasons
    )


def test_each_intervention_is_logged_once_with_its_reason(caplog):
    """A stop lasting many ticks is logged once, with the measured force in the message."""
    sup, _ = make(transient_lookahead_s=0.0)
    with caplog.at_level(logging.INFO, logger="dancempc.safety"):
        for k in range(50):
            tick(sup, k * DT, 0.0, np.zeros(3), force_body=(300.0, 0.0, 0.0))
    stops = [r for r in caplog.records if "force_transient at" in r.getMessage()]
    assert len(stops) == 1
    assert "300.0 N" in stops[0].getMessage()
    assert [e.reason for e in sup.events].count("force_transient") == 1


def test_disabled_supervisor_passes_commands_through():
    """With safety.enabled false, commands reach the drive unchanged (state 'disabled')."""
    sup, _ = make(enabled=False)
    d = tick(sup, 0.0, 0.0, np.array([5.0, 0.0, 0.0]), force_body=(900.0, 0.0, 0.0))
    assert d.mode == "disabled"
    np.testing.assert_allclose(d.cmd_world, [5.0, 0.0, 0.0])


def test_state_strings_and_counts():
    """safety_state parses into mode and reasons; stops and interventions count episodes."""
    assert parse_state("stop:force_transient+wheel_accel") == (
        "stop",
        ("force_transient", "wheel_accel"),
    )
    assert parse_state("normal") == ("normal", ())
    states = [
        "reduced:startup",
        "normal",
        "normal:wheel_accel",
        "normal:wheel_accel",
        "stop:watchdog",
        "stop:watchdog",
        "reduced:after_stop",
        "stop:solver_fault",
    ]
    assert stop_count(states) == 2
    # wheel_accel (1), watchdog (1), after_stop (1), solver_fault (1); startup not counted
    assert intervention_count(states) == 4
    assert set(REASONS) >= {"force_transient", "watchdog", "solver_fault", "estimator_stop"}


@pytest.mark.parametrize(
    ("updates", "message"),
    [
        ({"reduced_speed_mps": 1.0}, "reduced_speed_mps"),
        ({"reduced_yaw_rate_radps": 3.0}, "reduced_yaw_rate_radps"),
        ({"transient_force_n": 100.0}, "transient_force_n"),
        ({"release_force_n": 120.0}, "release_force_n"),
    ],
)
def test_inconsistent_limits_are_rejected_naming_the_key(updates, message):
    """A reduced speed above the normal one, or a release force above the stop force, is an
    invalid configuration; the error names the safety section and the key."""
    from dancempc import config as cfg
    from dancempc.errors import ConfigError

    data = {"name": "x", "reference": {"routine": [{"step": "CCL"}]}, "safety": updates}
    with pytest.raises(ConfigError, match=message) as info:
        cfg.load_dict(data)
    assert "safety" in info.value.keys
