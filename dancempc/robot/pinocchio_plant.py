"""The Pinocchio plant: the robot of :mod:`dancempc.robot.model` driven through its wheels.

Implements :class:`~dancempc.robot.base.Plant`: the base follows the world-frame velocity command
through the drive (Jacobian at the current heading, motor model with speed and acceleration
saturation), the torso is integrated on the Pinocchio model with the base's motion prescribed,
and the IMU model samples the ``imu`` frame's kinematics. Same conventions, state content, drive,
motor and IMU models as the linear plant (:mod:`dancempc.robot.linear`).
"""

from __future__ import annotations

import math
import operator
import struct
from collections.abc import Callable

import numpy as np

from dancempc.config import ExperimentConfig
from dancempc.robot.base import PlantState
from dancempc.robot.drive import Drive, MotorModel
from dancempc.robot.imu import ImuModel
from dancempc.robot.model import DancerModel, TorsoParameters
from dancempc.types import ImuSample

__all__ = ["PinocchioPlant"]


class PinocchioPlant:
    """The robot on the Pinocchio model (implements :class:`~dancempc.robot.base.Plant`).

    Each fixed plant step (``dt = 1 / plant.rate_hz``):

    1. the world-frame command is turned to the body frame at the current heading, to wheel
       speeds through the drive's Jacobian, and through the motor model (first order, speed and
       acceleration saturation); the wheels give the base's new body twist ``v_b`` and its
       derivative ``a_b = (v_b - v_b_prev) / dt``;
    2. the torso is integrated with the base's motion prescribed: ``semi_implicit`` is the
       drift-kick-drift Stormer-Verlet scheme (symplectic, second order, one dynamics evaluation
       a step; the mid-step rate in the damping and Coriolis terms is predicted from the last
       acceleration), ``rk4`` the classical Runge-Kutta scheme (four evaluations), both with
       ``v_b`` linear over the step;
    3. the base's planar joint integrates the new body twist exactly over the step.

    Every ``plant.rate_hz / imu.rate_hz`` steps the IMU model samples the ``imu`` frame's true
    angular velocity and specific force (Pinocchio frame kinematics).

    Parameters
    ----------
    config
        The experiment; uses ``plant``, ``drive`` and ``imu``.
    rng
        Random generator for the IMU.
    model
        A prebuilt :class:`DancerModel` (default: the one ``config.plant.pinocchio`` names).
    """

    def __init__(
        self,
        config: ExperimentConfig,
        rng: np.random.Generator,
        model: DancerModel | None = None,
    ) -> None:
        self.config = config
        self.model = DancerModel.from_config(config) if model is None else model
        self.dt_s = 1.0 / config.plant.rate_hz
        self._rate_hz = float(config.plant.rate_hz)
        self._imu_every = round(config.plant.rate_hz / config.imu.rate_hz)
        self.integrator = config.plant.pinocchio.integrator
        self.drive = Drive(config.drive)
        self.motors = MotorModel(self.drive)
        self.imu = ImuModel(config.imu, rng)
        self._jac_rows = [tuple(float(x) for x in row) for row in self.drive.jacobian_body]
        pinv = np.linalg.pinv(self.drive.jacobian_body)
        self._pinv_rows = [tuple(float(x) for x in row) for row in pinv]
        self._twist_from_wheels = _linear_map(self._pinv_rows)
        self._torso = self.model.torso_parameters()
        self._linearization = self.model.linearize()
        self.reset(np.zeros(3))

    # ------------------------------------------------------------------ torso model

    def linearize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous-time torso model ``x' = A x + B_accel a + B_force f`` about upright.

        States: (roll, pitch, twist) [rad] and their rates [rad/s]. Inputs: the base's body-frame
        acceleration (ax [m/s^2], ay [m/s^2], alpha [rad/s^2]) and the handle force (fx [N],
        fy [N], tz [N m]). From Pinocchio's RNEA derivatives (:meth:`DancerModel.linearize`).
        """
        lin = self._linearization
        return lin.a.copy(), lin.b_accel.copy(), lin.b_force.copy()

    def torso_parameters(self) -> TorsoParameters:
        """Effective per-axis inertia, K - m g l, handle height (:class:`TorsoParameters`)."""
        return self._torso

    @property
    def effective_stiffness(self) -> np.ndarray:
        """K - m g l per axis (roll, pitch, twist) [N m/rad]."""
        return self._torso.effective_stiffness_nm_per_rad.copy()

    # ------------------------------------------------------------------ Plant protocol

    def reset(self, pose0: np.ndarray) -> PlantState:
        """Put the robot at rest at ``pose0`` (x, y, theta), torso upright; return its state."""
        x, y, theta = (float(v) for v in pose0)
        self._k = 0
        self._pose = [x, y, theta]
        self._vel_world = [0.0, 0.0, 0.0]
        self._vel_body = [0.0, 0.0, 0.0]
        self._acc_body = [0.0, 0.0, 0.0]
        self._acc_world = np.zeros(3)
        self._q_t = [0.0, 0.0, 0.0]
        self._v_t = [0.0, 0.0, 0.0]
        self._a_t = [0.0, 0.0, 0.0]
        self.motors.reset()
        self.model.set_handle_force(None)
        return self.state

    @property
    def t_s(self) -> float:
        """Plant time [s]."""
        return self._k * self.dt_s

    @property
    def state(self) -> PlantState:
        """Current true state."""
        return PlantState(
            t_s=self.t_s,
            pose=np.array(self._pose),
            velocity=np.array(self._vel_world),
            accel=self._acc_world.copy(),
            torso_rad=np.array(self._q_t),
            torso_rate_radps=np.array(self._v_t),
            wheel_speeds_radps=self.motors.speeds_radps,
            wheel_accels_radps2=self.motors.accels_radps2,
        )

    def configuration(self) -> np.ndarray:
        """The full Pinocchio configuration ``(x, y, cos theta, sin theta, roll, pitch, twist)``.

        For visualisation or any Pinocchio algorithm on :attr:`DancerModel.model` at the robot's
        true world pose (the dynamics themselves run with the base at the origin).
        """
        x, y, theta = self._pose
        return np.array([x, y, math.cos(theta), math.sin(theta), *self._q_t])

    def set_torso_state(self, torso_rad: np.ndarray, torso_rate_radps: np.ndarray) -> None:
        """Place the torso at given joint angles [rad] and rates [rad/s] (tests, scenarios)."""
        self._q_t = np.array(torso_rad, dtype=float).reshape(3).tolist()
        self._v_t = np.array(torso_rate_radps, dtype=float).reshape(3).tolist()
        self._a_t = [0.0, 0.0, 0.0]

    def step(
        self, cmd_world: np.ndarray, handle_force_body: np.ndarray, duration_s: float
    ) -> list[ImuSample]:
        """Advance ``duration_s`` [s] under a world-frame velocity command and a handle force.

        Raises
        ------
        ValueError
            If ``duration_s`` is not a non-negative multiple of the plant step.
        """
        n = round(duration_s / self.dt_s)
        if not (n >= 0 and abs(n * self.dt_s - duration_s) <= 1e-9 * max(1.0, duration_s)):
            raise ValueError(
                f"duration_s = {duration_s!r} must be a non-negative multiple of the plant step "
                f"{self.dt_s} s"
            )
        cmd = [float(c) for c in cmd_world]
        if not all(math.isfinite(c) for c in cmd):
            cmd = [c if math.isfinite(c) else 0.0 for c in cmd]
        self.model.set_handle_force(handle_force_body)
        samples: list[ImuSample] = []
        vel_start = list(self._vel_world)
        rk4 = self.integrator == "rk4"
        # Standing still, untouched (the calibration pre-roll): if one substep leaves every bit
        # of the state as it was, so does each of the others (a substep is a function of the
        # state and the step's inputs alone), so only the clock and the IMU samples go on.
        still = not any(cmd) and not any(self.model.handle_force_list)
        for i in range(n):
            if still and i == 0:
                before = self._substep_state()
                self._substep(cmd, rk4)
                still = _same_bits(before, self._substep_state())
            elif not still:
                self._substep(cmd, rk4)
            self._k += 1
            if self._k % self._imu_every == 0:
                sample = self._measure()
                if sample is not None:
                    samples.append(sample)
        if n > 0:
            span = n * self.dt_s
            self._acc_world = np.array(
                [(a - b) / span for a, b in zip(self._vel_world, vel_start)]  # noqa: B905
            )
        return samples

    # ------------------------------------------------------------------ internals

    def _substep(self, cmd: list[float], rk4: bool) -> None:
        dt = self.dt_s
        theta = self._pose[2]
        c, s = math.cos(theta), math.sin(theta)
        bx = c * cmd[0] + s * cmd[1]
        by = -s * cmd[0] + c * cmd[1]
        bw = cmd[2]
        wheel_cmd = [r0 * bx + r1 * by + r2 * bw for r0, r1, r2 in self._jac_rows]
        wheels = self.motors.step_list(wheel_cmd, dt)
        old = self._vel_body
        new = self._twist_from_wheels(wheels)
        inv_dt = self._rate_hz
        acc = [(new[0] - old[0]) * inv_dt, (new[1] - old[1]) * inv_dt, (new[2] - old[2]) * inv_dt]
        if rk4:
            self._torso_rk4(old, new, acc)
        else:
            self._torso_verlet(old, new, acc)
        # Base pose: the planar joint integrated exactly (SE(2) exponential, as pinocchio.integrate)
        # under the new body twist held over the step.
        turn = dt * new[2]
        if abs(turn) > 1e-6:
            sinc, cosc = math.sin(turn) / turn, (1.0 - math.cos(turn)) / turn
        else:
            sinc, cosc = 1.0 - turn * turn / 6.0, 0.5 * turn
        fwd = dt * (sinc * new[0] - cosc * new[1])
        left = dt * (cosc * new[0] + sinc * new[1])
        pose = self._pose
        pose[0] += c * fwd - s * left
        pose[1] += s * fwd + c * left
        pose[2] = theta + turn
        c1, s1 = math.cos(pose[2]), math.sin(pose[2])
        self._vel_world = [c1 * new[0] - s1 * new[1], s1 * new[0] + c1 * new[1], new[2]]
        self._vel_body = new
        self._acc_body = acc

    def _substep_state(self) -> tuple[float, ...]:
        """Every number a substep reads from the plant and writes (the motors' included)."""
        return (
            *self._pose, *self._vel_world, *self._vel_body, *self._acc_body, *self._q_t,
            *self._v_t, *self._a_t, *self.motors.state(),
        )  # fmt: skip

    def _torso_verlet(self, v_b_old: list[float], v_b_new: list[float], a_b: list[float]) -> None:
        dt = self.dt_s
        half = 0.5 * dt
        v_mid = [
            0.5 * (v_b_old[0] + v_b_new[0]),
            0.5 * (v_b_old[1] + v_b_new[1]),
            0.5 * (v_b_old[2] + v_b_new[2]),
        ]
        q0, v0 = self._q_t, self._v_t
        q_half = [q0[0] + half * v0[0], q0[1] + half * v0[1], q0[2] + half * v0[2]]
        # Rate at mid-step for the velocity-dependent terms (damping, Coriolis), predicted with
        # the last step's acceleration: keeps the damping second order at one evaluation a step.
        a0 = self._a_t
        v_pred = [v0[0] + half * a0[0], v0[1] + half * a0[1], v0[2] + half * a0[2]]
        a_t = self.model.torso_acceleration_list(q_half, v_pred, v_mid, a_b)
        v1 = [v0[0] + dt * a_t[0], v0[1] + dt * a_t[1], v0[2] + dt * a_t[2]]
        self._q_t = [q_half[0] + half * v1[0], q_half[1] + half * v1[1], q_half[2] + half * v1[2]]
        self._v_t = v1
        self._a_t = a_t

    def _torso_rk4(self, v_b_old: list[float], v_b_new: list[float], a_b: list[float]) -> None:
        dt = self.dt_s
        h2, h6 = 0.5 * dt, dt / 6.0
        accel = self.model.torso_acceleration_list
        v_mid = [0.5 * (a + b) for a, b in zip(v_b_old, v_b_new)]  # noqa: B905
        q0, v0 = self._q_t, self._v_t
        k1v = accel(q0, v0, v_b_old, a_b)
        k2q = [v0[i] + h2 * k1v[i] for i in range(3)]
        k2v = accel([q0[i] + h2 * v0[i] for i in range(3)], k2q, v_mid, a_b)
        k3q = [v0[i] + h2 * k2v[i] for i in range(3)]
        k3v = accel([q0[i] + h2 * k2q[i] for i in range(3)], k3q, v_mid, a_b)
        k4q = [v0[i] + dt * k3v[i] for i in range(3)]
        k4v = accel([q0[i] + dt * k3q[i] for i in range(3)], k4q, v_b_new, a_b)
        self._q_t = [q0[i] + h6 * (v0[i] + 2.0 * k2q[i] + 2.0 * k3q[i] + k4q[i]) for i in range(3)]
        self._v_t = [v0[i] + h6 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i]) for i in range(3)]
        self._a_t = k4v

    def _measure(self) -> ImuSample | None:
        vel = self._vel_body
        acc = self._acc_body
        gyro, specific = self.model.imu_kinematics(self._q_t, self._v_t, self._a_t, vel, acc)
        # The base's classical acceleration in its own frame (odometry-known), and its yaw rate.
        base_accel_body = np.array([acc[0] - vel[2] * vel[1], acc[1] + vel[2] * vel[0], acc[2]])
        return self.imu.measure(
            self.t_s,
            gyro,
            specific,
            base_yaw_rate_radps=vel[2],
            base_accel_body_mps2=base_accel_body,
        )


def _same_bits(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Equal bit for bit (``0.0`` and ``-0.0`` differ; a NaN is never equal)."""
    return a == b and struct.pack(f"<{len(a)}d", *a) == struct.pack(f"<{len(b)}d", *b)


def _linear_map(rows: list[tuple[float, ...]]) -> Callable[[list[float]], list[float]]:
    """``x -> [row . x for row in rows]`` on plain lists, unrolled for 2 to 4 columns."""
    n = len(rows[0])
    if n == 2:
        (a, b), (c, d), (e, f) = rows
        return lambda x: [a * x[0] + b * x[1], c * x[0] + d * x[1], e * x[0] + f * x[1]]
    if n == 3:
        (a, b, c), (d, e, f), (g, h, i) = rows
        return lambda x: [
            a * x[0] + b * x[1] + c * x[2],
            d * x[0] + e * x[1] + f * x[2],
            g * x[0] + h * x[1] + i * x[2],
        ]
    if n == 4:
        (a, b, c, d), (e, f, g, h), (i, j, k, m) = rows
        return lambda x: [
            a * x[0] + b * x[1] + c * x[2] + d * x[3],
            e * x[0] + f * x[1] + g * x[2] + h * x[3],
            i * x[0] + j * x[1] + k * x[2] + m * x[3],
        ]
    return lambda x: [sum(map(operator.mul, row, x)) for row in rows]
