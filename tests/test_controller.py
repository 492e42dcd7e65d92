"""The Controller on its own: the API a robot uses, its log record, and its output under any input.

Its closed-loop behaviour in every experiment is pinned by tests/test_golden.py.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dancempc import simulate
from dancempc.controller import TICK_COLUMNS, Controller, TickRecord, columns_of, record_row
from dancempc.errors import DanceMpcError
from dancempc.human import make_human
from dancempc.robot.drive import rotation_world_to_body
from dancempc.types import BaseState, ImuSample
from tests.conftest import experiment

UNIT_SUFFIX = {
    "s": "_s",
    "m": "_m",
    "rad": "_rad",
    "m/s": "_mps",
    "rad/s": "_radps",
    "N": "_n",
    "N*m": "_nm",
}
"""What each unit's column name ends with (dimensionless ``1`` and text ``-``: anything)."""
TOL = 1e-9
"""Relative tolerance on a wheel limit (the supervisor keeps a 1e-9 margin)."""


def short(name: str = "ccl_push", **updates: object):
    """A short linear-plant run of an experiment (fast)."""
    return experiment(name, **{"plant.kind": "linear", "duration_s": 2.0, **updates})


def test_columns_are_unique_and_named_with_their_unit():
    names = [c.name for c in TICK_COLUMNS]
    assert len(names) == len(set(names))
    for col in TICK_COLUMNS:
        if col.unit in UNIT_SUFFIX:
            assert col.name.endswith(UNIT_SUFFIX[col.unit]), col
        else:
            assert col.unit in ("1", "-"), col
        assert col.description


def test_timeseries_columns_are_the_records_columns_in_one_order():
    """timeseries.csv = the controller's columns with the simulation's ground truth among them."""
    truth = [c.name for _, cols in columns_of(simulate.TruthRecord) for c in cols]
    tick = [c.name for c in TICK_COLUMNS]
    assert [c for c in simulate.COLUMNS if c in tick] == tick
    assert sorted(simulate.COLUMNS) == sorted(tick + truth)


def run_by_hand(config):
    """The loop a robot runtime would write, with a plant in the robot's place."""
    sensor_rng = np.random.default_rng(np.random.SeedSequence(config.seed).spawn(2)[0])
    plant = simulate.make_plant(config, sensor_rng)
    ctl = Controller(config, plant)
    plant.reset(ctl.reference.start_pose)
    human = make_human(config.human, ctl.reference)
    zero = np.zeros(3)
    while not ctl.calibrate(plant.step(zero, zero, ctl.dt_s)):
        pass
    rows, commands = [], []
    for k in range(int(round(config.duration_s / ctl.dt_s))):
        state = plant.state
        force = human.force_body(k * ctl.dt_s, state)
        command = ctl.tick(k * ctl.dt_s, BaseState(state.pose, state.velocity, state.accel))
        rows.append(record_row(command.record))
        commands.append(command)
        for sample in plant.step(command.velocity_world, force, ctl.dt_s):
            ctl.observe(sample)
    return ctl, rows, commands


@pytest.mark.parametrize("mode", ["paper", "mpc"])
def test_controller_by_hand_is_simulate_run(mode):
    """Driving a plant with the public API alone reproduces simulate.run exactly."""
    config = short(**{"corrector.mode": mode, "solver.time_budget_s": 1000.0})
    ctl, rows, commands = run_by_hand(config)
    reference = simulate.run(config)
    for i, col in enumerate(TICK_COLUMNS):
        if col.name == "solve_time_s":  # wall clock
            continue
        mine = [row[i] for row in rows]
        if col.unit == "-":
            assert mine == list(reference[col.name]), col.name
        else:
            np.testing.assert_array_equal(np.asarray(mine, float), reference[col.name], col.name)
    drive = ctl.drive
    for c in commands:  # the command's three views agree
        body = c.velocity_body
        np.testing.assert_allclose(body, rotation_world_to_body(c.theta_rad) @ c.velocity_world)
        np.testing.assert_allclose(
            c.wheel_speeds_radps, drive.jacobian_body @ body, rtol=1e-9, atol=1e-12
        )
        assert c.record.safety_state.split(":")[0] == c.mode


def test_tick_before_calibration_and_calibrating_twice_are_errors():
    config = short()
    sensor_rng = np.random.default_rng(0)
    plant = simulate.make_plant(config, sensor_rng)
    ctl = Controller(config, plant)
    plant.reset(ctl.reference.start_pose)
    base = BaseState(np.zeros(3), np.zeros(3))
    with pytest.raises(DanceMpcError, match="calibrate"):
        ctl.tick(0.0, base)
    still = [ImuSample(0.005 * k, np.zeros(3), np.array([0.0, 0.0, 9.81])) for k in range(400)]
    assert ctl.calibrate(still)
    with pytest.raises(DanceMpcError, match="calibrated already"):
        ctl.calibrate(still)
    assert np.all(np.isfinite(ctl.tick(0.0, base).velocity_world))


SPECIAL = [math.nan, math.inf, -math.inf, 1e12, -1e12, 0.0]


def _vectors(draw, n: int, scale: float, p_bad: float) -> np.ndarray:
    values = draw(st.lists(st.floats(-scale, scale), min_size=n, max_size=n))
    bad = draw(st.lists(st.sampled_from(SPECIAL), min_size=n, max_size=n))
    mask = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    return np.array([b if m and p_bad else v for v, b, m in zip(values, bad, mask, strict=True)])


@st.composite
def streams(draw):
    """Ticks of (IMU samples, base state), some of them garbage."""
    n_ticks = draw(st.integers(5, 25))
    garbage = draw(st.booleans())
    ticks = []
    for _ in range(n_ticks):
        n = draw(st.integers(0, 6))
        samples = [
            ImuSample(
                draw(st.floats(0.0, 100.0)),
                _vectors(draw, 3, 5.0, garbage),
                _vectors(draw, 3, 30.0, garbage),
            )
            for _ in range(n)
        ]
        base = BaseState(
            _vectors(draw, 3, 5.0, garbage),
            _vectors(draw, 3, 3.0, garbage),
            _vectors(draw, 3, 10.0, garbage),
        )
        ticks.append((samples, base))
    return ticks


_MPC: dict[str, Any] = {}


def fresh_controller(mpc: bool) -> Controller:
    """A calibrated controller (an MPC one reuses one corrector, reset: building it is slow)."""
    config = short(**{"corrector.mode": "mpc" if mpc else "paper", "corrector.mpc.horizon": 8})
    plant = simulate.make_plant(config, np.random.default_rng(0))
    corrector = None
    if mpc:
        if "mpc" not in _MPC:
            _MPC["mpc"] = Controller(config, plant).corrector
        corrector = _MPC["mpc"]
    ctl = Controller(config, plant, corrector)
    still = [ImuSample(0.005 * k, np.zeros(3), np.array([0.0, 0.0, 9.81])) for k in range(400)]
    assert ctl.calibrate(still)
    return ctl


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # NaN inputs on purpose
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ticks=streams(), mpc=st.booleans())
def test_any_input_gives_a_finite_command_within_the_wheel_limits(ticks, mpc):
    """NaN, infinite or absurd IMU samples and odometry (heading included): the command is
    finite and the wheel speeds and their change per tick stay within the drive's limits."""
    ctl = fresh_controller(mpc)
    drive, dt = ctl.drive, ctl.dt_s
    prev = np.zeros(drive.n_wheels)
    for k, (samples, base) in enumerate(ticks):
        for sample in samples:
            ctl.observe(sample)
        c = ctl.tick(k * dt, base)
        assert np.all(np.isfinite(c.velocity_world)) and np.all(np.isfinite(c.wheel_speeds_radps))
        assert np.max(np.abs(c.wheel_speeds_radps)) <= drive.wheel_speed_limit_radps * (1 + TOL)
        step = np.max(np.abs(c.wheel_speeds_radps - prev))
        assert step <= drive.wheel_accel_limit_radps2 * dt * (1 + TOL)
        prev = c.wheel_speeds_radps
        assert len(record_row(c.record)) == len(TICK_COLUMNS)


def test_record_row_follow_the_columns():
    """Each field's values land under its own columns."""
    fields = dict(columns_of(TickRecord))
    record = TickRecord(
        **{
            name: (np.arange(len(cols), dtype=float) + 10 * i if len(cols) > 1 else float(i))
            for i, (name, cols) in enumerate(fields.items())
        }
    )
    values = dict(zip([c.name for c in TICK_COLUMNS], record_row(record), strict=True))
    assert values["y_m"] == 10 * list(fields).index("pose") + 1.0
    assert values["torque_z_nm"] == 10 * list(fields).index("force_est") + 2.0
    assert values["safety_state"] == str(float(list(fields).index("safety_state")))


def _doc_example(marker: str) -> dict[str, Any]:
    """The Python block after ``<!-- example: marker -->`` in docs/hardware.md, executed."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "hardware.md").read_text()
    block = text.split(f"<!-- example: {marker} -->", 1)[1].split("```python\n", 1)[1]
    namespace: dict[str, Any] = {}
    exec(compile(block.split("```", 1)[0], f"docs/hardware.md ({marker})", "exec"), namespace)
    return namespace


class _SimulatedRobot:
    """A robot for the docs' loop: the experiment's plant and person, as ``simulate.run`` has
    them, behind ``read_imu()``, ``odometry()`` and ``send(body twist)``."""

    def __init__(self, config: Any) -> None:
        from dancempc.reference import build_reference
        from dancempc.robot.plants import make_plant

        self.config = config
        self.plant = make_plant(config, simulate._streams(config.seed)[0])
        self.human = make_human(config.human, build_reference(config.reference))
        self.plant.reset(build_reference(config.reference).start_pose)
        self.samples: list[ImuSample] = []
        self.ticks = 0  # music time starts with the first odometry read (the first tick)
        self.force = np.zeros(3)

    def read_imu(self) -> list[ImuSample]:
        out, self.samples = self.samples, []
        return out

    def odometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        state = self.plant.state
        self.force = self.human.force_body(self.ticks * self.config.dt_s, state)
        self.ticks += 1
        return state.pose, state.velocity, state.accel

    def send(self, body: np.ndarray) -> None:
        theta = float(self.plant.state.pose[2])
        world = rotation_world_to_body(theta).T @ np.asarray(body, dtype=float)
        self.samples += self.plant.step(world, self.force, self.config.dt_s)
        self.force = np.zeros(3)


@pytest.mark.parametrize("mode", ["paper", "mpc"])
def test_the_documented_own_loop_drives_a_robot_like_simulate_run(tmp_path, mode):
    """docs/hardware.md's loop, run against the simulated robot, commands what simulate.run
    commands (tolerance 1e-9 m/s, rad/s: the robot takes body twists, one rotation each way)."""
    from dancempc import config as cfg

    config = short(**{"corrector.mode": mode, "solver.time_budget_s": 1000.0})
    path = tmp_path / "experiment.yaml"
    path.write_text(cfg.dump(config))
    robot = _SimulatedRobot(config)
    n = round(config.duration_s / config.dt_s)
    commands = _doc_example("own-loop")["drive_robot"](path, robot, config.duration_s)
    assert len(commands) == n == robot.ticks
    reference = simulate.run(config)
    sent = np.array([c.velocity_world for c in commands])
    logged = np.column_stack(
        [reference[k] for k in ("vx_cmd_mps", "vy_cmd_mps", "omega_cmd_radps")]
    )
    np.testing.assert_allclose(sent, logged, rtol=0, atol=1e-9)
    assert float(np.abs(logged).max()) > 0.05  # the routine really moved the robot
    assert [c.mode for c in commands] == [s.split(":")[0] for s in reference["safety_state"]]
