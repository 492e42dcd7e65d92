"""The fast linear plant: a drive-limited base and a linear spring-mounted torso per axis.

Per torso axis (roll, pitch, twist), with the waist joint as pivot::

    I th'' + D th' + (K - m g l) th = h F - m l a_base        (pitch: F = fx, a = ax)
    roll:  the same with F = -fy, a = -ay (a force to the left tilts the top to the left)
    twist: I psi'' + D psi' + K psi = tz - I alpha_base       (no gravity term)

discretised exactly (zero-order hold) at the plant rate. The base follows the world-frame velocity
command through the drive's Jacobian and motor model, so wheel limits are physical. The IMU sits at
``imu_height_m`` above the waist on the torso; its specific force includes gravity, the base's
acceleration and the torso's angular acceleration (small-angle kinematics).
"""

from __future__ import annotations

import math

import numpy as np

from dancempc.config import ExperimentConfig
from dancempc.discretize import zoh
from dancempc.robot.base import PlantState
from dancempc.robot.drive import Drive, MotorModel, rotation_world_to_body
from dancempc.robot.imu import ImuModel
from dancempc.types import ImuSample

__all__ = ["GRAVITY_MPS2", "LinearPlant"]

GRAVITY_MPS2 = 9.80665


class LinearPlant:
    """Linear torso on springs over a drive-limited base (implements :class:`Plant`).

    Parameters
    ----------
    config
        The experiment; uses ``plant``, ``drive`` and ``imu``.
    rng
        Random generator for the IMU.
    """

    def __init__(self, config: ExperimentConfig, rng: np.random.Generator) -> None:
        p = config.plant.linear
        self.config = config
        self.dt_s = 1.0 / config.plant.rate_hz
        self._imu_every = round(config.plant.rate_hz / config.imu.rate_hz)
        self.drive = Drive(config.drive)
        self.motors = MotorModel(self.drive)
        self.imu = ImuModel(config.imu, rng)
        mgl = p.torso_mass_kg * GRAVITY_MPS2 * p.com_height_m
        ml = p.torso_mass_kg * p.com_height_m
        self.effective_stiffness = np.array(
            [
                p.stiffness_nm_per_rad[0] - mgl,
                p.stiffness_nm_per_rad[1] - mgl,
                p.stiffness_nm_per_rad[2],
            ]
        )
        if np.any(self.effective_stiffness <= 0.0):
            raise ValueError(
                "plant.linear.stiffness_nm_per_rad must exceed m g l = "
                f"{mgl:.1f} N m/rad for roll and pitch, or the torso falls over"
            )
        inertia = np.array(p.inertia_kgm2)
        # Inputs per axis: [generalised torque, base acceleration].
        self._ad = []
        self._bd = []
        self._input_gain = np.array(
            [[-p.handle_height_m, ml], [p.handle_height_m, -ml], [1.0, -inertia[2]]]
        )
        for axis in range(3):
            a_c = np.array(
                [
                    [0.0, 1.0],
                    [
                        -self.effective_stiffness[axis] / inertia[axis],
                        -p.damping_nms_per_rad[axis] / inertia[axis],
                    ],
                ]
            )
            b_c = np.array([[0.0], [1.0 / inertia[axis]]])
            ad, bd = zoh(a_c, b_c, self.dt_s)
            self._ad.append(ad)
            self._bd.append(bd[:, 0])
        self._inertia = inertia
        self._params = p
        self.reset(np.zeros(3))

    def linearize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous-time torso model ``x' = A x + B_accel a + B_force f`` about upright.

        States: (roll, pitch, twist) [rad] and their rates [rad/s]. Inputs: the base's body-frame
        acceleration (ax [m/s^2], ay [m/s^2], alpha [rad/s^2]) and the handle force (fx [N],
        fy [N], tz [N m]).
        """
        p = self._params
        inv_i = 1.0 / self._inertia
        a = np.zeros((6, 6))
        a[:3, 3:] = np.eye(3)
        a[3:, :3] = np.diag(-self.effective_stiffness * inv_i)
        a[3:, 3:] = np.diag(-np.array(p.damping_nms_per_rad) * inv_i)
        ml = p.torso_mass_kg * p.com_height_m
        b_accel = np.zeros((6, 3))
        b_accel[3, 1] = ml * inv_i[0]  # roll <- +m l ay
        b_accel[4, 0] = -ml * inv_i[1]  # pitch <- -m l ax
        b_accel[5, 2] = -self._inertia[2] * inv_i[2]  # twist <- -I alpha
        b_force = np.zeros((6, 3))
        b_force[3, 1] = -p.handle_height_m * inv_i[0]  # roll <- -h fy
        b_force[4, 0] = p.handle_height_m * inv_i[1]  # pitch <- +h fx
        b_force[5, 2] = inv_i[2]
        return a, b_accel, b_force

    # ------------------------------------------------------------------ Plant protocol

    def reset(self, pose0: np.ndarray) -> PlantState:
        """Put the robot at rest at ``pose0``, torso upright."""
        self._t = 0.0
        self._k = 0
        self._pose = np.array(pose0, dtype=float)
        self._vel = np.zeros(3)
        self._acc = np.zeros(3)
        self._tilt = np.zeros((3, 2))  # per axis: angle [rad], rate [rad/s]
        self._tilt_acc = np.zeros(3)
        self.motors.reset()
        return self.state

    @property
    def state(self) -> PlantState:
        """Current true state."""
        return PlantState(
            t_s=self._t,
            pose=self._pose.copy(),
            velocity=self._vel.copy(),
            accel=self._acc.copy(),
            torso_rad=self._tilt[:, 0].copy(),
            torso_rate_radps=self._tilt[:, 1].copy(),
            wheel_speeds_radps=self.motors.speeds_radps,
            wheel_accels_radps2=self.motors.accels_radps2,
        )

    def step(
        self, cmd_world: np.ndarray, handle_force_body: np.ndarray, duration_s: float
    ) -> list[ImuSample]:
        """Advance ``duration_s`` under a world-frame velocity command and a handle force."""
        n = round(duration_s / self.dt_s)
        samples: list[ImuSample] = []
        cmd_world = np.asarray(cmd_world, dtype=float)
        force = np.asarray(handle_force_body, dtype=float)
        generalised = np.array([force[1], force[0], force[2]])  # roll<-fy, pitch<-fx, twist<-tz
        vel_start = self._vel.copy()
        for _ in range(n):
            self._substep(cmd_world, generalised)
            self._k += 1
            if self._k % self._imu_every == 0:
                sample = self._measure()
                if sample is not None:
                    samples.append(sample)
        if n > 0:
            self._acc = (self._vel - vel_start) / (n * self.dt_s)
        return samples

    # ------------------------------------------------------------------ internals

    def _substep(self, cmd_world: np.ndarray, generalised: np.ndarray) -> None:
        dt = self.dt_s
        theta = self._pose[2]
        to_body = rotation_world_to_body(theta)
        cmd_body = to_body @ cmd_world
        vel_body_old = to_body @ self._vel
        wheels = self.motors.step(self.drive.wheel_speeds(cmd_body), dt)
        vel_body = self.drive.body_twist(wheels)
        acc_body = (vel_body - vel_body_old) / dt
        # Torso inputs: roll, pitch, twist.
        base_acc = np.array([acc_body[1], acc_body[0], acc_body[2]])
        u = self._input_gain[:, 0] * generalised + self._input_gain[:, 1] * base_acc
        for axis in range(3):
            old_rate = self._tilt[axis, 1]
            self._tilt[axis] = self._ad[axis] @ self._tilt[axis] + self._bd[axis] * u[axis]
            self._tilt_acc[axis] = (self._tilt[axis, 1] - old_rate) / dt
        # Base: semi-implicit, mid-heading integration.
        c, s = math.cos(theta + 0.5 * dt * vel_body[2]), math.sin(theta + 0.5 * dt * vel_body[2])
        vel_world = np.array(
            [c * vel_body[0] - s * vel_body[1], s * vel_body[0] + c * vel_body[1], vel_body[2]]
        )
        self._pose += dt * vel_world
        self._vel = vel_world
        self._acc_body = acc_body
        self._t += dt

    def _measure(self) -> ImuSample | None:
        p = self._params
        roll, pitch = self._tilt[0, 0], self._tilt[1, 0]
        roll_rate, pitch_rate, twist_rate = self._tilt[:, 1]
        acc_body = getattr(self, "_acc_body", np.zeros(3))
        h = p.imu_height_m
        # Acceleration of the IMU point in the base's level frame, plus gravity (specific force).
        f_level = np.array(
            [acc_body[0] + h * self._tilt_acc[1], acc_body[1] - h * self._tilt_acc[0], GRAVITY_MPS2]
        )
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        # Torso orientation in the level frame: Ry(pitch) @ Rx(roll); the IMU sees R^T f.
        rot = np.array([[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]])
        acc_imu = rot.T @ f_level
        gyro = np.array([roll_rate, pitch_rate, self._vel[2] + twist_rate])
        return self.imu.measure(
            self._t,
            gyro,
            acc_imu,
            base_yaw_rate_radps=float(self._vel[2]),
            base_accel_body_mps2=acc_body.copy(),
        )
