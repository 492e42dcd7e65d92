"""Wheel drives: kinematics of the three drives, and limits the motors never exceed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import DriveConfig, load_dict
from dancempc.robot.drive import Drive, MotorModel, rotation_world_to_body

KINDS = ("omni3", "mecanum4", "differential")

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
speeds = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)


def _drive(kind: str, **values) -> Drive:
    return Drive(DriveConfig(kind=kind, **values))


@pytest.mark.parametrize("kind", KINDS)
def test_body_twist_round_trip(kind):
    """body_twist(wheel_speeds(t)) == t for every twist the drive can make."""
    drive = _drive(kind)
    rng = np.random.default_rng(0)
    for _ in range(20):
        twist = rng.uniform(-1.0, 1.0, 3)
        if not drive.holonomic:
            twist[1] = 0.0
        np.testing.assert_allclose(drive.body_twist(drive.wheel_speeds(twist)), twist, atol=1e-12)


def test_differential_cannot_move_sideways():
    drive = _drive("differential")
    assert not drive.holonomic
    np.testing.assert_array_equal(drive.wheel_speeds([0.0, 0.5, 0.0]), [0.0, 0.0])
    np.testing.assert_array_equal(drive.lateral_constraint_body, [0.0, 1.0, 0.0])


def test_known_wheel_speeds():
    """Hand-computed wheel speeds: forward and spinning motions of each drive."""
    omni = _drive("omni3", wheel_radius_m=0.05, base_radius_m=0.2)
    # Wheel at 90 deg (on the left side) rolls backward when the base moves forward.
    np.testing.assert_allclose(omni.wheel_speeds([0.5, 0.0, 0.0])[0], -10.0)
    np.testing.assert_allclose(omni.wheel_speeds([0.0, 0.0, 1.0]), [4.0, 4.0, 4.0])
    mec = _drive("mecanum4", wheel_radius_m=0.05, half_length_m=0.2, half_width_m=0.2)
    np.testing.assert_allclose(mec.wheel_speeds([0.0, 0.5, 0.0]), [-10.0, 10.0, 10.0, -10.0])
    diff = _drive("differential", wheel_radius_m=0.05, half_width_m=0.2)
    np.testing.assert_allclose(diff.wheel_speeds([0.0, 0.0, 1.0]), [-4.0, 4.0])


@given(theta=st.floats(-10.0, 10.0), twist=st.tuples(speeds, speeds, speeds))
def test_world_jacobian_rotates_into_the_body_frame(theta, twist):
    drive = _drive("omni3")
    twist = np.array(twist)
    np.testing.assert_allclose(
        drive.jacobian_world(theta) @ twist,
        drive.wheel_speeds(rotation_world_to_body(theta) @ twist),
        rtol=1e-9,
        atol=1e-6,
    )


@settings(max_examples=150, deadline=None)
@given(
    kind=st.sampled_from(KINDS),
    commands=st.lists(
        st.tuples(any_float, any_float, any_float, any_float), min_size=1, max_size=30
    ),  # fmt: skip
    dt=st.floats(1e-4, 0.1),
    tau=st.floats(0.0, 0.2),
    speed_limit=st.floats(0.5, 50.0),
    accel_limit=st.floats(0.5, 200.0),
)
def test_motor_never_exceeds_limits(kind, commands, dt, tau, speed_limit, accel_limit):
    """Whatever the wheel-speed command (NaN, inf, huge), |w| and |dw/dt| stay within limits."""
    drive = _drive(kind, wheel_speed_limit_radps=speed_limit, wheel_accel_limit_radps2=accel_limit,
                   motor_time_constant_s=tau)  # fmt: skip
    motors = MotorModel(drive)
    n = drive.n_wheels
    for command in commands:
        wheels = motors.step(np.array(command[:n]), dt)
        assert np.all(np.isfinite(wheels))
        assert np.max(np.abs(wheels)) <= speed_limit * (1.0 + 1e-12)
        assert np.max(np.abs(motors.accels_radps2)) <= accel_limit * (1.0 + 1e-9)


@settings(max_examples=25, deadline=None)
@given(
    kind=st.sampled_from(KINDS),
    commands=st.lists(st.tuples(any_float, any_float, any_float), min_size=1, max_size=8),
    theta=st.floats(-math.pi, math.pi),
)
def test_plant_wheels_never_exceed_limits(kind, commands, theta):
    """The Pinocchio plant's wheels stay within their limits whatever the world command."""
    from dancempc.robot.pinocchio_plant import PinocchioPlant

    config = load_dict(
        {"name": "drive_test", "reference": {"routine": [{"step": "CCL"}]},
         "drive": {"kind": kind}}
    )  # fmt: skip
    plant = _plant_cache(config)
    plant.reset(np.array([0.0, 0.0, theta]))
    drive = plant.drive
    for command in commands:
        plant.step(np.array(command), np.zeros(3), 0.02)
        state = plant.state
        assert np.all(np.isfinite(state.pose))
        assert np.max(np.abs(state.wheel_speeds_radps)) <= drive.wheel_speed_limit_radps * (
            1 + 1e-12
        )
        assert np.max(np.abs(state.wheel_accels_radps2)) <= drive.wheel_accel_limit_radps2 * (
            1 + 1e-9
        )
    assert isinstance(plant, PinocchioPlant)


_PLANTS: dict[str, object] = {}


def _plant_cache(config):
    from dancempc.robot.pinocchio_plant import PinocchioPlant

    key = config.drive.kind
    if key not in _PLANTS:
        _PLANTS[key] = PinocchioPlant(config, np.random.default_rng(0))
    return _PLANTS[key]


def test_motor_first_order_response():
    """Below the limits the wheel speed follows a step as 1 - exp(-t / tau)."""
    drive = _drive("omni3", motor_time_constant_s=0.05, wheel_accel_limit_radps2=1e6)
    motors = MotorModel(drive)
    for _ in range(50):
        motors.step(np.array([2.0, -1.0, 0.5]), 0.001)
    expected = -math.expm1(-0.05 / 0.05)
    np.testing.assert_allclose(motors.speeds_radps, np.array([2.0, -1.0, 0.5]) * expected,
                               rtol=1e-12)  # fmt: skip


def test_saturation_keeps_the_direction():
    """A command above the speed limit is scaled as a whole vector (the direction is kept)."""
    drive = _drive("omni3", wheel_speed_limit_radps=10.0, motor_time_constant_s=0.0,
                   wheel_accel_limit_radps2=1e9)  # fmt: skip
    motors = MotorModel(drive)
    wheels = motors.step(np.array([30.0, -15.0, 5.0]), 0.01)
    np.testing.assert_allclose(wheels, [10.0, -5.0, 5.0 / 3.0])


def test_motor_rejects_bad_time_step():
    motors = MotorModel(_drive("omni3"))
    for dt in (0.0, -1e-3, math.nan, math.inf):
        with pytest.raises(ValueError, match="dt_s"):
            motors.step(np.zeros(3), dt)
