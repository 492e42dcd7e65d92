"""``dancempc sim-robot``: the simulated robot (plant + the experiment's human) in real time.

It speaks the robot's side of the wire protocol (:mod:`dancempc.runtime.wire`): every control
period it takes the latest velocity command, steps the plant (Pinocchio or linear, as the
experiment says) under it and the person's force, and sends the IMU samples that fell due and one
odometry packet (pose, body twist and body acceleration; the plant's true state, i.e. perfect
odometry).

Like a robot's firmware it has a command watchdog: no command for ``command_timeout_s`` and it
drives zero velocity. The person's force follows music time, which the robot learns from the first
command it receives (a command's ``t_s`` is the controller's music time); before that (the
calibration) nobody touches it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dancempc.config import ExperimentConfig
from dancempc.human import make_human
from dancempc.reference import build_reference
from dancempc.robot.drive import rotation_world_to_body
from dancempc.runtime.links import Downlink
from dancempc.runtime.pacing import GridPacer, Pacer

__all__ = ["ROBOT_COLUMNS", "SimRobotResult", "run_sim_robot"]

log = logging.getLogger(__name__)

ROBOT_COLUMNS: tuple[str, ...] = (
    "robot_t_s", "music_t_s",
    "x_m", "y_m", "theta_rad",
    "vx_cmd_body_mps", "vy_cmd_body_mps", "omega_cmd_radps",
    "human_force_x_n", "human_force_y_n", "human_torque_z_nm",
    "roll_true_rad", "pitch_true_rad", "twist_true_rad",
    "command_age_s",
)  # fmt: skip
"""Columns of the robot's ``robot.csv``, one row per period, the state at its end (music_t_s NaN
before the first command; the command and force are those held during the period)."""


@dataclass
class SimRobotResult:
    """What the simulated robot saw.

    Attributes
    ----------
    data
        One array per :data:`ROBOT_COLUMNS` entry, one entry per control period.
    commands
        Valid commands received.
    watchdog_ticks
        Periods driven at zero because no command came for ``command_timeout_s``.
    late_ticks
        Periods whose step ended after their slot (the simulation could not keep up).
    link
        The link's counters (:meth:`LinkStats.as_dict`).
    """

    data: dict[str, np.ndarray]
    commands: int
    watchdog_ticks: int
    late_ticks: int
    link: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """For ``summary.json`` and the command line."""
        d = self.data
        x, y = d["x_m"], d["y_m"]
        moved = float(np.hypot(x[-1] - x[0], y[-1] - y[0])) if len(x) else 0.0
        return {
            "periods": int(len(d["robot_t_s"])),
            "commands": self.commands,
            "watchdog_ticks": self.watchdog_ticks,
            "late_ticks": self.late_ticks,
            "distance_moved_m": moved,
            "final_pose": [float(d[k][-1]) for k in ("x_m", "y_m", "theta_rad")]
            if len(d["x_m"])
            else None,
            "link": self.link,
        }


def run_sim_robot(
    config: ExperimentConfig,
    link: Downlink,
    duration_s: float,
    *,
    pacer: Pacer | None = None,
    clock: Callable[[], float] = time.perf_counter,
    command_timeout_s: float = 0.2,
    stop_when: Callable[[], bool] | None = None,
) -> SimRobotResult:
    """Run the simulated robot for ``duration_s`` [s] of its own time (module docstring)."""
    from dancempc.simulate import make_plant

    dt = config.dt_s
    sensor_seed, _ = np.random.SeedSequence(config.seed).spawn(2)
    plant = make_plant(config, np.random.default_rng(sensor_seed))
    reference = build_reference(config.reference)
    human = make_human(config.human, reference)
    state = plant.reset(reference.start_pose)
    pacer = pacer if pacer is not None else GridPacer(dt, clock)
    rows: list[tuple[float, ...]] = []
    twist = np.zeros(3)
    last_command_wall = -math.inf
    music_offset: float | None = None
    commands = watchdog = late = 0
    n = int(math.ceil(duration_s / dt - 1e-9))
    pacer.start()
    try:
        for _ in range(n):
            if stop_when is not None and stop_when():
                break
            deadline = pacer.deadline()
            received = link.commands(0.0)
            now = clock()
            if received:
                commands += len(received)
                latest = received[-1]
                twist = np.array(latest.twist_body, dtype=float)
                last_command_wall = now
                if music_offset is None and latest.t_s >= 0.0:
                    music_offset = state.t_s - latest.t_s
            age = now - last_command_wall
            if age > command_timeout_s:
                if commands:
                    watchdog += 1
                twist = np.zeros(3)
            music_t = state.t_s - music_offset if music_offset is not None else math.nan
            force = (
                np.asarray(human.force_body(music_t, state), dtype=float)
                if music_offset is not None
                else np.zeros(3)
            )
            theta = float(state.pose[2])
            cmd_world = rotation_world_to_body(theta).T @ twist
            samples = plant.step(cmd_world, force, dt)
            state = plant.state
            for sample in samples:
                link.send_imu(sample)
            to_body = rotation_world_to_body(float(state.pose[2]))
            link.send_odometry(
                state.t_s, state.pose, to_body @ state.velocity, to_body @ state.accel
            )
            music_after = state.t_s - music_offset if music_offset is not None else math.nan
            rows.append(
                (
                    state.t_s, music_after, *state.pose, *twist, *force, *state.torso_rad,
                    age if math.isfinite(age) else math.nan,
                )
            )  # fmt: skip
            if clock() > deadline:
                late += 1
            pacer.wait()
    except KeyboardInterrupt:
        log.warning("sim-robot: interrupted")
    data = {
        name: np.asarray([r[i] for r in rows], dtype=float) for i, name in enumerate(ROBOT_COLUMNS)
    }
    return SimRobotResult(
        data=data,
        commands=commands,
        watchdog_ticks=watchdog,
        late_ticks=late,
        link=link.stats.as_dict(),
    )
