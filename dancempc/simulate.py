"""The closed-loop runner: ``run(config) -> Run``.

One control tick (period ``dt = 1 / control.rate_hz``) at music time ``t_k = k dt``:

1. the IMU samples that arrived during the previous tick have already gone through the estimator;
   relative angles (10) -> dead-band (11) -> force map (12) -> state judgement -> admittance (13);
2. the corrector (paper or MPC) turns the reference, the measured pose and the human velocity into a
   world-frame velocity command;
3. the safety supervisor (:mod:`dancempc.safety`) bounds the command that reaches the drive;
   the row is logged (its decision in ``safety_state``);
4. the plant advances one tick under the command and the person's force, producing IMU samples.

Before ``t = 0`` the robot stands still and untouched while the estimator collects the N1
calibration samples (eq. 10). All randomness comes from ``config.seed``: the sensor and the human
draw from their own streams, so both modes of a comparison see bit-identical noise and input.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from dancempc import faults, variability
from dancempc.config import ExperimentConfig
from dancempc.correctors.base import Corrector, CorrectorInput
from dancempc.correctors.paper import PaperCorrector
from dancempc.detectors import DivergenceDetector, StuckImuDetector
from dancempc.errors import DanceMpcError, DivergenceError
from dancempc.estimate import make_estimator
from dancempc.estimation import Calibration, deadband
from dancempc.following import (
    PassivityController,
    PhaseFollower,
    StiffnessEstimator,
    compliant_stop,
    wheel_guard,
)
from dancempc.human import make_human
from dancempc.intent import Admittance, ForceMap, IntentGate
from dancempc.reference import Reference, build_reference
from dancempc.robot.base import Plant
from dancempc.robot.drive import Drive, rotation_world_to_body
from dancempc.safety import SafetySupervisor
from dancempc.selfmotion import SelfMotionModel
from dancempc.types import ImuSample

__all__ = ["COLUMNS", "Run", "corrected_waypoints", "make_corrector", "make_plant", "run"]

log = logging.getLogger(__name__)

COLUMNS: tuple[str, ...] = (
    "t_s",
    "x_m", "y_m", "theta_rad",
    "vx_mps", "vy_mps", "omega_radps",
    "x_des_m", "y_des_m", "theta_des_rad",
    "x_ref_m", "y_ref_m", "theta_ref_rad",
    "vx_cmd_mps", "vy_cmd_mps", "omega_cmd_radps",
    "roll_rad", "pitch_rad", "twist_rad",
    "roll_rel_rad", "pitch_rel_rad", "twist_rel_rad",
    "roll_true_rad", "pitch_true_rad", "twist_true_rad",
    "force_x_n", "force_y_n", "torque_z_nm",
    "spring_force_x_n", "spring_force_y_n", "spring_torque_z_nm",
    "accepted_x_n", "accepted_y_n", "accepted_z_nm",
    "human_force_x_n", "human_force_y_n", "human_torque_z_nm",
    "qh_x_mps", "qh_y_mps", "qh_z_radps",
    "active_x", "active_y", "active_z",
    "wheel_speed_ratio_max", "wheel_accel_ratio_max",
    "demand_speed_ratio_max", "demand_accel_ratio_max",
    "solve_time_s", "solver_status", "iterations", "fallback",
    "safety_state",
)  # fmt: skip
"""Columns of ``timeseries.csv``; the suffix of each name is its unit."""
STRING_COLUMNS = ("solver_status", "fallback", "safety_state")
"""Columns of :data:`COLUMNS` that hold strings."""


@dataclass
class Run:
    """The result of one closed-loop run.

    Attributes
    ----------
    config
        The resolved experiment configuration.
    data
        One array per column of :data:`COLUMNS` (one entry per control tick); ``solver_status``
        and ``fallback`` hold strings.
    reference
        The music-timed reference.
    waypoints_corrected
        (M, 3) waypoints after the run's final correction (eq. 15; paper mode), else the desired.
    wall_time_s
        Wall-clock time the run took [s].
    extras
        Anything else worth keeping (counts, notes).
    """

    config: ExperimentConfig
    data: dict[str, np.ndarray]
    reference: Reference
    waypoints_corrected: np.ndarray
    wall_time_s: float
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def mode(self) -> str:
        """The corrector mode that ran."""
        return self.config.corrector.mode

    def __getitem__(self, column: str) -> np.ndarray:
        return self.data[column]


def corrected_waypoints(reference: Reference, data: dict[str, np.ndarray]) -> np.ndarray:
    """Eq. (15): waypoint i shifted by the deviation (ref - desired) accumulated before it."""
    offset = np.column_stack(
        [data[f"{a}_ref_{u}"] - data[f"{a}_des_{u}"] for a, u in (("x", "m"), ("y", "m"))]
        + [data["theta_ref_rad"] - data["theta_des_rad"]]
    )
    waypoints = reference.waypoints.copy()
    if len(data["t_s"]):
        for axis in range(3):
            waypoints[:, axis] += np.interp(
                reference.waypoint_times_s, data["t_s"], offset[:, axis]
            )
    return waypoints


def make_plant(config: ExperimentConfig, rng: np.random.Generator) -> Plant:
    """Build the plant the experiment selects."""
    if config.plant.kind == "linear":
        from dancempc.robot.linear import LinearPlant

        return LinearPlant(config, rng)
    from dancempc.robot.model import PinocchioPlant

    return PinocchioPlant(config, rng)


def make_corrector(
    config: ExperimentConfig,
    reference: Reference,
    drive: Drive,
    torso: tuple[np.ndarray, np.ndarray] | None = None,
) -> Corrector:
    """Build the corrector the experiment selects.

    ``torso`` is the plant's torso linearisation ``(A, B_accel)`` (states roll, pitch, twist and
    rates; input the base's body acceleration); with ``corrector.mpc.torso_model`` the MPC uses it
    to penalise the tilt its own accelerations cause.
    """
    if config.corrector.mode == "paper":
        return PaperCorrector(config.corrector.paper, reference, config.dt_s)
    from dancempc.correctors.mpc import MpcCorrector

    if not config.corrector.mpc.torso_model:
        torso = None
    if config.corrector.mode == "paper_feedback":
        mpc = config.corrector.mpc.model_copy(update={"k1": config.corrector.paper.k1})
        return MpcCorrector(
            mpc, config.solver, reference, drive, config.dt_s, torso=torso, offset_model="paper"
        )
    return MpcCorrector(
        config.corrector.mpc, config.solver, reference, drive, config.dt_s, torso=torso
    )


def _spring_gain(a_c: np.ndarray, b_force: np.ndarray) -> np.ndarray:
    """3x3 map of the relative (roll, pitch, twist) to the static handle force (fx, fy, tz).

    From the plant's linearisation about upright: at rest ``0 = A21 th + Bf2 F``, so
    ``F = -Bf2^-1 A21 th`` (the spring law, about (K - m g l) / h per axis).
    """
    return -np.linalg.solve(b_force[3:, :], a_c[3:, :3])


class _GyroZero:
    """Gyro offset from the mean of the first ``n`` finite still samples, then subtracted."""

    def __init__(self, n: int) -> None:
        self._n = n
        self._sum = np.zeros(3)
        self._count = 0
        self.offset_radps = np.zeros(3)

    @property
    def done(self) -> bool:
        return self._count >= self._n

    def add(self, sample: ImuSample) -> None:
        if np.all(np.isfinite(sample.gyro_radps)):
            self._sum += sample.gyro_radps
            self._count += 1
            if self.done:
                self.offset_radps = self._sum / self._count

    def apply(self, sample: ImuSample) -> ImuSample:
        return replace(sample, gyro_radps=sample.gyro_radps - self.offset_radps)


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    sensor, human = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(sensor), np.random.default_rng(human)


def run(
    config: ExperimentConfig,
    progress: Callable[[int, int], None] | None = None,
    corrector: Corrector | None = None,
) -> Run:
    """Simulate one experiment in closed loop.

    Parameters
    ----------
    config
        A validated experiment.
    progress
        Called as ``progress(tick, n_ticks)`` now and then (for a progress bar).
    corrector
        Use this corrector instead of building the one the config names (tests, fault injection).
    """
    wall0 = time.perf_counter()
    config = variability.resolve(config)
    dt = config.dt_s
    sensor_rng, _human_rng = _streams(config.seed)
    reference = build_reference(config.reference)
    duration = config.duration_s if config.duration_s is not None else reference.duration_s
    n_ticks = int(round(duration / dt))
    plant = make_plant(config, sensor_rng)
    drive = Drive(config.drive)
    human = make_human(config.human, reference)
    estimator = make_estimator(config.estimator.kind, config.estimator, 1.0 / config.imu.rate_hz)
    calibration = Calibration(config.estimator.calibration_samples)
    db = config.estimator.deadband
    thresholds = np.array([db.roll_rad, db.pitch_rad, db.twist_rad])
    force_map = ForceMap(config.intent.force_map)
    gate = IntentGate(config.intent.gate)
    admittance = Admittance(config.intent.admittance, dt)
    # The torso linearisation, once: self-motion compensation, the MPC's torso model and the
    # supervisor's spring-law force all use it.
    a_c, b_accel, b_force = plant.linearize()
    if corrector is None:
        corrector = make_corrector(config, reference, drive, (a_c, b_accel))
    corrector = faults.install_corrector_fault(corrector, config)  # safety.inject (issue 8)
    pose0 = reference.start_pose
    state = plant.reset(pose0)
    self_motion = (
        SelfMotionModel(a_c, b_accel, dt) if config.estimator.self_motion_compensation else None
    )
    corrector.reset(pose0)

    # Calibration pre-roll, still and untouched: first the gyro offset (mean of N1 rates, as an
    # IMU driver zeroes its gyro at start-up), then the attitude baseline (eq. 10, N1 samples).
    n1 = config.estimator.calibration_samples
    gyro_zero = _GyroZero(n1)
    angles = np.zeros(3)
    zero = np.zeros(3)
    for _ in range(20 * n1 + 100):
        for sample in plant.step(zero, zero, dt):
            if not gyro_zero.done:
                gyro_zero.add(sample)
                continue
            angles = estimator.update(gyro_zero.apply(sample))
            calibration.add(angles)
        if calibration.done:
            break
    if not calibration.done:
        raise DanceMpcError("calibration did not complete: the IMU delivered too few samples")
    plant_t0 = plant.state.t_s
    faults.install_sensor_faults(plant, config, plant_t0)  # imu.fault_* (issue 8)
    supervisor = SafetySupervisor(config.safety, drive, dt)
    stuck = StuckImuDetector(config.safety.detectors, config.imu.rate_hz)  # issue 15
    divergence = DivergenceDetector(config.safety.detectors)
    stuck_signs: list[str] = []
    spring_gain = _spring_gain(a_c, b_force)
    follow = config.intent.following
    passivity = PassivityController(follow.reserve_j) if follow.enabled else None
    stiffness = (
        StiffnessEstimator(follow.stiffness_time_constant_s)
        if follow.enabled and follow.damping_per_stiffness_s > 0.0
        else None
    )
    damping0 = config.intent.admittance.damping_ns_per_m
    phase = (
        PhaseFollower(follow.phase_rate_max, follow.phase_lead_force_n, follow.phase_lead_max_s)
        if follow.enabled
        else None
    )

    data: dict[str, list[Any]] = {name: [] for name in COLUMNS}
    prev_wheel_cmd = np.zeros(drive.n_wheels)
    prev_cmd = np.zeros(3)
    every = max(1, n_ticks // 50)
    for k in range(n_ticks):
        t = k * dt
        state = plant.state
        true_force = human.force_body(t, state)
        relative = calibration.relative(angles)
        if self_motion is not None:
            relative = relative - self_motion.tilt_rad
        relative = deadband(relative, thresholds, db.mode)
        force_est = force_map.force_body(relative)
        # The supervisor needs the physical force, which eq. (12) saturates by design (at
        # force_max_n, far below the ISO limits): the spring law of the linearised torso instead.
        force_spring = spring_gain @ relative
        t_ref = phase.phase_s if phase is not None else t
        desired_speed = float(np.hypot(*reference.velocity(t_ref)[:2]))
        accepted, active = gate.update(force_est, desired_speed, dt)
        if stiffness is not None:
            k_hat = stiffness.step(
                rotation_world_to_body(float(state.pose[2])).T @ force_spring, state.velocity, dt
            )
            admittance.set_planar_damping(
                min(
                    max(damping0, follow.damping_per_stiffness_s * k_hat),
                    follow.damping_max_ns_per_m,
                )
            )
        if follow.enabled and follow.admittance_force == "spring":
            qh_body = admittance.step(np.where(active, force_spring, 0.0))
        else:
            qh_body = admittance.step(accepted)
        theta = float(state.pose[2])
        to_world = rotation_world_to_body(theta).T
        qh_world = to_world @ qh_body
        out = corrector.step(
            CorrectorInput(
                t_s=t_ref,
                pose=state.pose,
                velocity=state.velocity,
                q_human=qh_world,
                human_active=active,
                force_body=accepted,
                torso_rad=relative,
            )
        )
        cmd_corrector = out.cmd
        if passivity is not None:
            cmd_corrector = passivity.step(to_world @ force_spring, out.cmd, dt).cmd_world
        if phase is not None:
            phase.step(
                t, to_world @ accepted, reference.velocity(t_ref), dt, bool(active[:2].any())
            )
        safety = supervisor.step(
            t, theta, cmd_corrector, out.status, out.fallback, force_spring,
            estimator.healthy, estimator.bias_radps, relative, stuck_signs,
        )  # fmt: skip
        cmd = safety.cmd_world
        if follow.enabled and safety.state.startswith("stop"):
            cmd = compliant_stop(
                to_world @ force_spring,
                prev_cmd,
                dt,
                follow.stop_yield_force_n,
                follow.stop_yield_damping_ns_per_m,
                follow.stop_yield_speed_mps,
                follow.stop_yield_accel_mps2,
            )
            cmd = wheel_guard(
                cmd,
                prev_wheel_cmd,
                drive.jacobian_world(theta),
                drive.wheel_speed_limit_radps,
                drive.wheel_accel_limit_radps2,
                dt,
            )
            supervisor.applied(drive.jacobian_world(theta) @ cmd)
        prev_cmd = cmd
        applied = getattr(corrector, "applied", None)
        if applied is not None and follow.enabled:
            applied(cmd)
        jacobian = drive.jacobian_world(theta)
        wheel_cmd = jacobian @ cmd
        wheel_acc = (wheel_cmd - prev_wheel_cmd) / dt
        # What the corrector asked the wheels for, before the supervisor bounded it.
        demand = jacobian @ np.where(np.isfinite(out.cmd), out.cmd, 0.0)
        demand_acc = (demand - prev_wheel_cmd) / dt
        prev_wheel_cmd = wheel_cmd
        desired = reference.pose(t)
        row = (
            t, *state.pose, *state.velocity, *desired, *out.pose_ref, *cmd,
            *angles, *relative, *state.torso_rad, *force_est, *force_spring, *accepted,
            *true_force,
            *qh_body, *active.astype(float),
            float(np.max(np.abs(wheel_cmd))) / drive.wheel_speed_limit_radps,
            float(np.max(np.abs(wheel_acc))) / drive.wheel_accel_limit_radps2,
            float(np.max(np.abs(demand))) / drive.wheel_speed_limit_radps,
            float(np.max(np.abs(demand_acc))) / drive.wheel_accel_limit_radps2,
            out.solve_time_s, out.status, out.iterations, out.fallback,
            safety.state,
        )  # fmt: skip
        for name, value in zip(COLUMNS, row, strict=True):
            data[name].append(value)
        for sample in plant.step(cmd, true_force, dt):
            angles = estimator.update(gyro_zero.apply(sample))
            supervisor.observe_sample(estimator.last_flags)
            stuck.observe(sample)
        after = plant.state
        stuck_signs = stuck.tick(after.velocity, cmd)
        diverged = divergence.check(after.pose, after.velocity, after.torso_rad)
        if config.safety.detectors.enabled and diverged is not None:
            log.error("run %s: the plant diverged at t=%.3f s: %s", config.name, t + dt, diverged)
            raise DivergenceError(t + dt, diverged)
        if self_motion is not None:
            after = plant.state
            self_motion.step(rotation_world_to_body(float(after.pose[2])) @ after.accel)
        if progress is not None and (k % every == 0 or k == n_ticks - 1):
            progress(k + 1, n_ticks)

    arrays = {
        name: np.asarray(values, dtype=object if name in STRING_COLUMNS else float)
        for name, values in data.items()
    }
    waypoints = corrected_waypoints(reference, arrays)
    wall = time.perf_counter() - wall0
    log.info("run %s (%s): %d ticks in %.2f s", config.name, config.corrector.mode, n_ticks, wall)
    return Run(
        config=config,
        data=arrays,
        reference=reference,
        waypoints_corrected=waypoints,
        wall_time_s=wall,
        extras={
            "plant_time_at_start_s": plant_t0,
            "n_ticks": n_ticks,
            "safety_events": list(supervisor.events),
        },
    )
