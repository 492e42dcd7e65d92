"""The Pinocchio model of the robot: a velocity-controlled base and a torso on springs.

Frames: world x, y on the floor, z up; body (base) frame x forward, y left, z up. The URDF
(``models/dancer.urdf``) holds a base link and a torso on three revolute joints at the waist,
roll (about x), pitch (about y), twist (about z) in that order; the planar root joint of the base
(configuration ``(x, y, cos theta, sin theta)``, velocity ``(vx, vy, omega)`` in the body frame)
is added in code. The springs and dampers come from the parameter file (``models/dancer.yaml``).

The base is velocity-controlled through stiff wheels, so its motion is a known input, and only the
torso is integrated. With ``q_t, v_t`` the torso joint angles and rates, ``v_b, a_b`` the base's
body twist and its time derivative (the planar joint's velocity and acceleration), the torso's
acceleration is the CRBA + RNEA partition of the full model's dynamics::

    M_tt(q_t) a_t = -K q_t - D v_t - rnea_t(q, [v_b, v_t], [a_b, 0], f_ext)

where ``M_tt`` is the torso block of the mass matrix (computed on the fixed-base torso model,
whose mass matrix is exactly that block) and ``rnea_t`` the torso rows of the full model's
inverse dynamics with the torso accelerations set to zero: gravity, Coriolis and centrifugal
terms of the base's rotation, and the inertial torque of the base's acceleration.

The person's force (fx, fy, tz) acts at the ``handle`` frame with its direction fixed in the base
frame (horizontal, whatever the torso's tilt); it enters RNEA as a ``pinocchio.Force`` on the
handle's parent joint, expressed in that joint's local frame.

The torso's dynamics do not depend on the base's pose (gravity is vertical, the floor level), so
the Pinocchio configuration used here always has the base at the origin with heading 0: the
Pinocchio world frame *is* the base frame at the current instant. The plant tracks the base's
world pose separately.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pinocchio as pin
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from dancempc.config import ExperimentConfig, read_yaml
from dancempc.errors import ConfigError

__all__ = [
    "DancerModel",
    "DancerParams",
    "TorsoLinearization",
    "TorsoParameters",
    "load_params",
]

Vec3 = tuple[float, float, float]
FloatSeq = np.ndarray | Sequence[float]
"""A vector given as an array or a plain sequence of floats."""


# ---------------------------------------------------------------------------- parameter file


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class JointNames(_Strict):
    """Names of the waist joints in the URDF, per torso axis."""

    roll: str = "waist_roll"
    pitch: str = "waist_pitch"
    twist: str = "waist_twist"


class FrameNames(_Strict):
    """Names of the sensor and interaction frames in the URDF."""

    imu: str = "imu"
    handle: str = "handle"


class UrdfCheck(_Strict):
    """Values the URDF must hold (documented with their reasoning in the parameter file)."""

    base_mass_kg: float | None = Field(None, gt=0.0)
    waist_height_m: float | None = None
    ring_mass_kg: list[Annotated[float, Field(gt=0.0)]] | None = None
    torso_mass_kg: float | None = Field(None, gt=0.0)
    torso_com_height_m: float | None = None
    torso_inertia_com_kgm2: Vec3 | None = None
    imu_height_m: float | None = None
    handle_height_m: float | None = None


class DancerParams(_Strict):
    """The parameter file next to a URDF: springs, dampers, joint and frame names."""

    joints: JointNames = JointNames()
    frames: FrameNames = FrameNames()
    stiffness_nm_per_rad: Vec3 = Field(description="waist springs, roll, pitch, twist [N m/rad]")
    damping_nms_per_rad: Vec3 = Field(description="waist dampers, roll, pitch, twist [N m s/rad]")
    gravity_mps2: float = Field(9.80665, gt=0.0)
    urdf_check: UrdfCheck | None = None

    @field_validator("stiffness_nm_per_rad")
    @classmethod
    def _positive(cls, value: Vec3) -> Vec3:
        if min(value) <= 0.0:
            raise ValueError("every stiffness must be > 0")
        return value

    @field_validator("damping_nms_per_rad")
    @classmethod
    def _nonneg(cls, value: Vec3) -> Vec3:
        if min(value) < 0.0:
            raise ValueError("every damping must be >= 0")
        return value


def load_params(path: str | Path) -> DancerParams:
    """Read and validate a robot parameter file (``models/dancer.yaml``).

    Raises
    ------
    ConfigError
        Naming each bad key, its value and what is allowed.
    """
    data = read_yaml(path)
    try:
        return DancerParams.model_validate(data)
    except ValidationError as error:
        problems = [
            (".".join(str(p) for p in item["loc"]), item.get("input"), item["msg"])
            for item in error.errors()
        ]
        raise ConfigError(problems, str(path)) from None


# ---------------------------------------------------------------------------- results


@dataclass(frozen=True)
class TorsoParameters:
    """Effective per-axis values of the torso about upright (roll, pitch, twist).

    Each axis behaves, for small motions, as ``I th'' + D th' + (K - m g l) th = input``.

    Attributes
    ----------
    inertia_kgm2
        Diagonal of the torso mass matrix (CRBA) at upright [kg m^2].
    stiffness_nm_per_rad
        Spring stiffness K [N m/rad].
    damping_nms_per_rad
        Damping D [N m s/rad].
    gravity_stiffness_nm_per_rad
        m g l of the mass above each joint (0 for twist, whose axis is vertical) [N m/rad].
    effective_stiffness_nm_per_rad
        K - m g l [N m/rad].
    sprung_mass_kg
        Mass above each joint [kg].
    com_height_m
        Height of that mass's centre above the waist [m].
    handle_height_m
        Handle above the waist [m].
    imu_height_m
        IMU above the waist [m].
    natural_frequency_hz
        sqrt((K - m g l) / I) / (2 pi) [Hz].
    damping_ratio
        D / (2 sqrt((K - m g l) I)) [-].
    """

    inertia_kgm2: np.ndarray
    stiffness_nm_per_rad: np.ndarray
    damping_nms_per_rad: np.ndarray
    gravity_stiffness_nm_per_rad: np.ndarray
    effective_stiffness_nm_per_rad: np.ndarray
    sprung_mass_kg: np.ndarray
    com_height_m: np.ndarray
    handle_height_m: float
    imu_height_m: float
    natural_frequency_hz: np.ndarray
    damping_ratio: np.ndarray


@dataclass(frozen=True)
class TorsoLinearization:
    """Continuous-time torso model about upright and at rest: ``x' = A x + B_accel a + B_force f``.

    State ``x = (roll, pitch, twist [rad], their rates [rad/s])``; inputs the base's body
    acceleration ``a = (ax [m/s^2], ay [m/s^2], alpha [rad/s^2])`` and the handle force
    ``f = (fx [N], fy [N], tz [N m])`` in the base frame.
    """

    a: np.ndarray
    b_accel: np.ndarray
    b_force: np.ndarray
    state_names: tuple[str, ...] = (
        "roll_rad", "pitch_rad", "twist_rad", "roll_rate_radps", "pitch_rate_radps",
        "twist_rate_radps",
    )  # fmt: skip
    input_accel_names: tuple[str, ...] = ("ax_mps2", "ay_mps2", "alpha_radps2")
    input_force_names: tuple[str, ...] = ("fx_n", "fy_n", "tz_nm")


# ---------------------------------------------------------------------------- the model


class DancerModel:
    """The robot's Pinocchio model with its waist springs; torso dynamics, IMU kinematics.

    Parameters
    ----------
    urdf_path
        The URDF (a base link and the three waist joints; the planar root is added here).
    params_path
        The parameter file (springs, dampers, joint/frame names, URDF check).
    stiffness_nm_per_rad, damping_nms_per_rad
        Overrides of the file's springs and dampers (roll, pitch, twist), or None.

    Raises
    ------
    ConfigError
        If a file is missing or invalid, a named joint or frame is absent, the joints are not
        roll, pitch, twist in that order, or the URDF does not hold the checked values.
    """

    def __init__(
        self,
        urdf_path: str | Path,
        params_path: str | Path,
        *,
        stiffness_nm_per_rad: Vec3 | None = None,
        damping_nms_per_rad: Vec3 | None = None,
    ) -> None:
        urdf_path = Path(urdf_path)
        if not urdf_path.is_file():
            raise ConfigError([("plant.pinocchio.urdf", str(urdf_path), "an existing URDF file")])
        self.params = load_params(params_path)
        p = self.params
        self.urdf_path = urdf_path
        self.stiffness_nm_per_rad = np.array(
            p.stiffness_nm_per_rad if stiffness_nm_per_rad is None else stiffness_nm_per_rad,
            dtype=float,
        )
        self.damping_nms_per_rad = np.array(
            p.damping_nms_per_rad if damping_nms_per_rad is None else damping_nms_per_rad,
            dtype=float,
        )
        if self.stiffness_nm_per_rad.shape != (3,) or np.any(self.stiffness_nm_per_rad <= 0.0):
            raise ConfigError([("stiffness_nm_per_rad", stiffness_nm_per_rad, "three values > 0")])
        if self.damping_nms_per_rad.shape != (3,) or np.any(self.damping_nms_per_rad < 0.0):
            raise ConfigError([("damping_nms_per_rad", damping_nms_per_rad, "three values >= 0")])

        model = pin.buildModelFromUrdf(str(urdf_path), pin.JointModelPlanar())
        model.gravity = pin.Motion(np.array([0.0, 0.0, -p.gravity_mps2, 0.0, 0.0, 0.0]))
        names = [p.joints.roll, p.joints.pitch, p.joints.twist]
        self._check_structure(model, names)
        self.model = model
        self.data = model.createData()
        root = model.getJointId("root_joint")
        self.torso_model = pin.buildReducedModel(model, [root], pin.neutral(model))
        self.torso_model.gravity = model.gravity
        self.torso_data = self.torso_model.createData()
        self.gravity_mps2 = float(p.gravity_mps2)

        self.imu_frame_id = self._frame_id(model, p.frames.imu, "frames.imu")
        self.handle_frame_id = self._frame_id(model, p.frames.handle, "frames.handle")
        handle = model.frames[self.handle_frame_id]
        self._handle_joint = int(handle.parentJoint)
        self._handle_joint_torso = int(self.torso_model.getJointId(model.names[self._handle_joint]))
        # The handle's position in its parent joint's frame [m].
        self._handle_in_joint = np.array(handle.placement.translation)
        # Preallocated buffers of the hot path.
        self._q = pin.neutral(model)
        self._q_torso_view = self._q[4:7]  # the torso model's configuration, shared storage
        self._v = np.zeros(model.nv)
        self._a = np.zeros(model.nv)
        self._stiffness = [float(x) for x in self.stiffness_nm_per_rad]
        self._damping = [float(x) for x in self.damping_nms_per_rad]
        self._r_handle = [float(x) for x in self._handle_in_joint]
        self._force_base_list = [0.0, 0.0, 0.0]
        self._fext = pin.StdVec_Force()
        for _ in range(model.njoints):
            self._fext.append(pin.Force.Zero())
        self._zero_force = pin.Force.Zero()
        self._force_active = False
        # Views into Pinocchio's own storage (eigenpy returns references): the handle joint's
        # rotation in the torso data (updated by computeMinverse) and the handle joint's entry
        # of fext. Checked once here; if the binding copies instead, a slower path is used.
        self._rotation_view = self.torso_data.oMi[self._handle_joint_torso].rotation
        self._wrench_view = self._fext[self._handle_joint].vector
        self._views_ok = self._check_views()
        self._check_physics(stiffness_nm_per_rad is None)
        if p.urdf_check is not None:
            self._check_urdf(p.urdf_check)

    def _check_views(self) -> bool:
        probe = np.array([0.1, -0.2, 0.3])
        pin.computeMinverse(self.torso_model, self.torso_data, probe)
        fresh = self.torso_data.oMi[self._handle_joint_torso].rotation
        rotation_ok = np.array_equal(self._rotation_view, fresh) and not np.allclose(
            fresh, np.eye(3)
        )
        self._wrench_view[:] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        wrench_ok = np.array_equal(self._fext[self._handle_joint].vector, self._wrench_view)
        self._wrench_view[:] = 0.0
        if not wrench_ok:
            self._fext[self._handle_joint] = pin.Force.Zero()
        return bool(rotation_ok and wrench_ok)

    @classmethod
    def from_config(cls, config: ExperimentConfig) -> DancerModel:
        """Build the model an experiment names (``plant.pinocchio``)."""
        pc = config.plant.pinocchio
        return cls(
            config.resolve_path(pc.urdf),
            config.resolve_path(pc.params),
            stiffness_nm_per_rad=pc.stiffness_nm_per_rad,
            damping_nms_per_rad=pc.damping_nms_per_rad,
        )

    # ------------------------------------------------------------------ checks

    @staticmethod
    def _frame_id(model: pin.Model, name: str, key: str) -> int:
        if not model.existFrame(name):
            frames = [f.name for f in model.frames]
            raise ConfigError([(key, name, f"a frame of the URDF, one of {frames}")])
        return int(model.getFrameId(name))

    @staticmethod
    def _check_structure(model: pin.Model, names: list[str]) -> None:
        actual = list(model.names)[2:]
        if model.njoints != 5 or actual != names:
            raise ConfigError(
                [
                    (
                        "joints",
                        actual,
                        f"the URDF must hold exactly the revolute chain {names} after the base",
                    )
                ]
            )
        for name in names:
            joint = model.joints[model.getJointId(name)]
            if joint.nq != 1 or joint.nv != 1:
                raise ConfigError([("joints", name, "a revolute joint (one degree of freedom)")])

    def _check_urdf(self, check: UrdfCheck) -> None:
        model = self.model
        ids = [model.getJointId(n) for n in self.joint_names]
        base_body = model.inertias[1]
        torso = model.inertias[ids[2]]
        waist = model.jointPlacements[ids[0]].translation[2]
        observed: dict[str, Any] = {
            "base_mass_kg": base_body.mass,
            "waist_height_m": waist,
            "ring_mass_kg": [model.inertias[ids[0]].mass, model.inertias[ids[1]].mass],
            "torso_mass_kg": torso.mass,
            "torso_com_height_m": torso.lever[2],
            "torso_inertia_com_kgm2": list(np.diag(torso.inertia)),
            "imu_height_m": self._frame_height(self.imu_frame_id),
            "handle_height_m": self._frame_height(self.handle_frame_id),
        }
        problems = []
        for key, expected in check.model_dump().items():
            if expected is None:
                continue
            if not np.allclose(observed[key], expected, rtol=1e-6, atol=1e-9):
                problems.append(
                    (f"urdf_check.{key}", expected, f"the URDF holds {observed[key]!r}")
                )
        if problems:
            raise ConfigError(problems, str(self.urdf_path))

    def _check_physics(self, stiffness_from_params: bool) -> None:
        """Refuse a model that cannot stand: a negative mass or inertia, or a spring < m g l."""
        model = self.model
        problems: list[tuple[str, Any, str]] = []
        for i in range(1, model.njoints):
            inertia = model.inertias[i]
            name = model.names[i]
            if not inertia.mass >= 0.0:
                problems.append((f"mass of the bodies on joint {name}", inertia.mass, ">= 0 kg"))
            eig = np.linalg.eigvalsh(np.asarray(inertia.inertia))
            if not eig.min() >= -1e-12:
                problems.append(
                    (
                        f"rotational inertia of the bodies on joint {name}",
                        [float(e) for e in eig],
                        "positive semi-definite (principal moments >= 0 kg m^2)",
                    )
                )
        if problems:
            raise ConfigError(problems, str(self.urdf_path))
        params = self.torso_parameters()
        weak = [
            axis
            for axis, effective in zip(
                ("roll", "pitch"), params.effective_stiffness_nm_per_rad[:2], strict=True
            )
            if not effective > 0.0
        ]
        if weak:
            key = (
                "stiffness_nm_per_rad (robot parameter file)"
                if stiffness_from_params
                else "plant.pinocchio.stiffness_nm_per_rad"
            )
            mgl = ", ".join(f"{g:.1f}" for g in params.gravity_stiffness_nm_per_rad[:2])
            raise ConfigError(
                [
                    (
                        key,
                        [float(k) for k in self.stiffness_nm_per_rad],
                        f"the {' and '.join(weak)} spring must be stiffer than the model's "
                        f"m g l (roll, pitch: {mgl} N m/rad), or the torso falls over",
                    )
                ]
            )

    def _frame_height(self, frame_id: int) -> float:
        data = self.model.createData()
        pin.framesForwardKinematics(self.model, data, pin.neutral(self.model))
        waist = data.oMi[self.model.getJointId(self.joint_names[0])].translation[2]
        return float(data.oMf[frame_id].translation[2] - waist)

    # ------------------------------------------------------------------ properties

    @property
    def joint_names(self) -> tuple[str, str, str]:
        """The waist joints (roll, pitch, twist)."""
        j = self.params.joints
        return (j.roll, j.pitch, j.twist)

    @property
    def handle_height_m(self) -> float:
        """Handle above the waist at upright [m]."""
        return self._frame_height(self.handle_frame_id)

    @property
    def imu_height_m(self) -> float:
        """IMU above the waist at upright [m]."""
        return self._frame_height(self.imu_frame_id)

    # ------------------------------------------------------------------ dynamics

    def set_handle_force(self, handle_force_body: np.ndarray | None) -> None:
        """Set the person's force (fx [N], fy [N], tz [N m]) in the base frame, held until reset."""
        if handle_force_body is None:
            fx = fy = tz = 0.0
        else:
            fx, fy, tz = (float(x) for x in handle_force_body)
            if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(tz)):
                raise ValueError(f"handle force must be finite, got {handle_force_body!r}")
        self._force_active = fx != 0.0 or fy != 0.0 or tz != 0.0
        self._force_base_list = [fx, fy, tz]
        if not self._force_active:
            if self._views_ok:
                self._wrench_view[:] = 0.0
            else:
                self._fext[self._handle_joint] = self._zero_force

    @property
    def handle_force_list(self) -> list[float]:
        """The force :meth:`set_handle_force` set: fx [N], fy [N], tz [N m] (base frame)."""
        return list(self._force_base_list)

    def torso_acceleration(
        self,
        q_t: np.ndarray,
        v_t: np.ndarray,
        base_velocity_body: np.ndarray,
        base_accel_body: np.ndarray,
    ) -> np.ndarray:
        """Torso joint accelerations [rad/s^2] under springs, gravity, base motion and the force.

        Parameters
        ----------
        q_t, v_t
            Torso joint angles [rad] and rates [rad/s] (roll, pitch, twist).
        base_velocity_body
            The base's body twist (vx [m/s], vy [m/s], omega [rad/s]).
        base_accel_body
            Its time derivative (the planar joint's acceleration) [m/s^2, m/s^2, rad/s^2].

        The handle force is the one last given to :meth:`set_handle_force`.
        """
        return np.array(
            self.torso_acceleration_list(
                [float(x) for x in q_t],
                [float(x) for x in v_t],
                [float(x) for x in base_velocity_body],
                [float(x) for x in base_accel_body],
            )
        )

    def torso_acceleration_list(
        self, q_t: list[float], v_t: list[float], v_b: list[float], a_b: list[float]
    ) -> list[float]:
        """:meth:`torso_acceleration` on plain lists (the plant's hot path)."""
        # Element by element: numpy converts a list assigned to a slice first (twice the time).
        q, v, a = self._q, self._v, self._a
        q[4], q[5], q[6] = q_t
        v[0], v[1], v[2], v[3], v[4], v[5] = v_b[0], v_b[1], v_b[2], v_t[0], v_t[1], v_t[2]
        a[0], a[1], a[2] = a_b
        # M_tt^-1 on the fixed-base torso model (whose mass matrix is the torso block).
        m_inv = pin.computeMinverse(self.torso_model, self.torso_data, self._q_torso_view)
        if self._force_active:
            self._update_handle_wrench()
        tau = pin.rnea(self.model, self.data, q, v, a, self._fext).tolist()
        k, d = self._stiffness, self._damping
        r0 = -k[0] * q_t[0] - d[0] * v_t[0] - tau[3]
        r1 = -k[1] * q_t[1] - d[1] * v_t[1] - tau[4]
        r2 = -k[2] * q_t[2] - d[2] * v_t[2] - tau[5]
        # Upper triangle only (the C++ algorithm fills that; some bindings mirror it).
        (m00, m01, m02), (_, m11, m12), (_, _, m22) = m_inv.tolist()
        return [
            m00 * r0 + m01 * r1 + m02 * r2,
            m01 * r0 + m11 * r1 + m12 * r2,
            m02 * r0 + m12 * r1 + m22 * r2,
        ]

    def _update_handle_wrench(self) -> None:
        """Put the handle force into ``fext``: in the parent joint's frame, about its origin.

        Needs the torso model's placements at the current configuration (computeMinverse sets
        them). With ``R`` the joint's rotation in the base frame and ``r`` the handle's position
        in the joint frame: ``f_j = R^T f``, ``tau_j = R^T t + r x f_j``.
        """
        if self._views_ok:
            rot = self._rotation_view.tolist()
        else:  # a binding that copies, or a computeMinverse that does not set oMi
            pin.forwardKinematics(self.torso_model, self.torso_data, self._q_torso_view)
            rot = self.torso_data.oMi[self._handle_joint_torso].rotation.tolist()
        fx, fy, tz = self._force_base_list
        # Columns of R are the joint axes in the base frame: (R^T f)_i = R[0][i] fx + R[1][i] fy.
        lx = rot[0][0] * fx + rot[1][0] * fy
        ly = rot[0][1] * fx + rot[1][1] * fy
        lz = rot[0][2] * fx + rot[1][2] * fy
        rx, ry, rz = self._r_handle
        ax = rot[2][0] * tz + ry * lz - rz * ly
        ay = rot[2][1] * tz + rz * lx - rx * lz
        az = rot[2][2] * tz + rx * ly - ry * lx
        if self._views_ok:
            w = self._wrench_view
            w[0], w[1], w[2], w[3], w[4], w[5] = lx, ly, lz, ax, ay, az
        else:
            self._fext[self._handle_joint] = pin.Force(np.array([lx, ly, lz, ax, ay, az]))

    def imu_kinematics(
        self,
        q_t: FloatSeq,
        v_t: FloatSeq,
        a_t: FloatSeq,
        base_velocity_body: FloatSeq,
        base_accel_body: FloatSeq,
    ) -> tuple[np.ndarray, np.ndarray]:
        """True gyro rate [rad/s] and specific force [m/s^2] of the ``imu`` frame, in that frame.

        The specific force is the frame's classical acceleration minus gravity, so an IMU at rest
        reads +g along its z axis when upright.
        """
        model, data = self.model, self.data
        q, v, a = self._q, self._v, self._a
        q[4], q[5], q[6] = q_t
        v[0], v[1], v[2] = base_velocity_body
        v[3], v[4], v[5] = v_t
        a[0], a[1], a[2] = base_accel_body
        a[3], a[4], a[5] = a_t
        pin.forwardKinematics(model, data, q, v, a)
        a[3] = a[4] = a[5] = 0.0
        fid = self.imu_frame_id
        gyro = pin.getFrameVelocity(model, data, fid, pin.LOCAL).angular
        acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL).linear.tolist()
        # Gravity (0, 0, -g) in the IMU frame is -g times the third row of R (IMU -> base).
        row = pin.updateFramePlacement(model, data, fid).rotation[2].tolist()
        g = self.gravity_mps2
        specific = np.array([acc[0] + g * row[0], acc[1] + g * row[1], acc[2] + g * row[2]])
        return gyro, specific

    def torso_energy_j(self, q_t: np.ndarray, v_t: np.ndarray) -> float:
        """Torso energy with the base at rest [J]: kinetic + gravity (0 upright) + springs."""
        model, data = self.torso_model, self.torso_data
        q_t = np.asarray(q_t, dtype=float)
        v_t = np.asarray(v_t, dtype=float)
        kinetic = pin.computeKineticEnergy(model, data, q_t, v_t)
        potential = pin.computePotentialEnergy(model, data, q_t)
        potential -= pin.computePotentialEnergy(model, data, np.zeros(3))
        spring = 0.5 * float(np.sum(self.stiffness_nm_per_rad * q_t * q_t))
        return float(kinetic + potential + spring)

    # ------------------------------------------------------------------ about upright

    def torso_parameters(self) -> TorsoParameters:
        """Per-axis inertia (CRBA), m g l (subtree mass and centre of mass) and derived values."""
        model = self.model
        data = model.createData()
        q = pin.neutral(model)
        mass_matrix = pin.crba(model, data, q)
        pin.forwardKinematics(model, data, q)
        ids = [model.getJointId(n) for n in self.joint_names]
        inertia = np.array([mass_matrix[3 + k, 3 + k] for k in range(3)])
        # Mass and centre of mass of each joint's subtree, in the world, from the bodies'
        # inertias (the frame of Pinocchio's own data.com[j] differs between versions).
        sprung, com_height = np.zeros(3), np.zeros(3)
        for k, j in enumerate(ids):
            bodies = list(model.subtrees[j])
            masses = np.array([model.inertias[i].mass for i in bodies])
            centres = np.array([data.oMi[i].act(model.inertias[i].lever) for i in bodies])
            sprung[k] = masses.sum()
            com = masses @ centres / sprung[k]
            com_height[k] = com[2] - data.oMi[j].translation[2]
        gravity = self.gravity_mps2
        jacobians = pin.computeJointJacobians(model, data, q)
        axes = [jacobians[3:6, 3 + k] for k in range(3)]
        # m g l acts on a horizontal axis only: scale by the axis' horizontal share.
        horizontal = np.array([math.hypot(axis[0], axis[1]) for axis in axes])
        gravity_stiffness = sprung * gravity * com_height * horizontal**2
        effective = self.stiffness_nm_per_rad - gravity_stiffness
        with np.errstate(invalid="ignore", divide="ignore"):
            frequency = np.sqrt(np.maximum(effective, 0.0) / inertia) / (2.0 * math.pi)
            ratio = self.damping_nms_per_rad / (2.0 * np.sqrt(np.maximum(effective, 0.0) * inertia))
        return TorsoParameters(
            inertia_kgm2=inertia,
            stiffness_nm_per_rad=self.stiffness_nm_per_rad.copy(),
            damping_nms_per_rad=self.damping_nms_per_rad.copy(),
            gravity_stiffness_nm_per_rad=gravity_stiffness,
            effective_stiffness_nm_per_rad=effective,
            sprung_mass_kg=sprung,
            com_height_m=com_height,
            handle_height_m=self.handle_height_m,
            imu_height_m=self.imu_height_m,
            natural_frequency_hz=frequency,
            damping_ratio=ratio,
        )

    def linearize(self) -> TorsoLinearization:
        """The torso about upright and at rest, from Pinocchio's RNEA derivatives.

        ``a_t = M_tt^-1 (-K q - D v - rnea_t(q, v, [a_b, 0]) + J_t^T w)`` differentiated at
        ``q = v = a_b = w = 0``: ``d rnea / dq``, ``d rnea / dv`` and ``M = d rnea / da`` from
        ``computeRNEADerivatives``, and the handle Jacobian (base-aligned axes) for the force.
        """
        model = self.model
        data = model.createData()
        q = pin.neutral(model)
        zero = np.zeros(model.nv)
        dtau_dq, dtau_dv, dtau_da = pin.computeRNEADerivatives(model, data, q, zero, zero)
        mass = np.triu(dtau_da) + np.triu(dtau_da, 1).T
        t = slice(3, 6)
        m_inv = np.linalg.inv(mass[t, t])
        jac = pin.computeFrameJacobian(
            model, data, q, self.handle_frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        wrench_from_input = np.zeros((6, 3))  # (fx, fy, tz) -> (f, tau) at the handle
        wrench_from_input[0, 0] = wrench_from_input[1, 1] = wrench_from_input[5, 2] = 1.0
        a = np.zeros((6, 6))
        a[0:3, 3:6] = np.eye(3)
        a[3:6, 0:3] = m_inv @ (-np.diag(self.stiffness_nm_per_rad) - dtau_dq[t, t])
        a[3:6, 3:6] = m_inv @ (-np.diag(self.damping_nms_per_rad) - dtau_dv[t, t])
        b_accel = np.zeros((6, 3))
        b_accel[3:6] = -m_inv @ mass[t, 0:3]
        b_force = np.zeros((6, 3))
        b_force[3:6] = m_inv @ jac[:, t].T @ wrench_from_input
        return TorsoLinearization(a=a, b_accel=b_accel, b_force=b_force)


def __getattr__(name: str) -> Any:
    """``PinocchioPlant`` lives in :mod:`dancempc.robot.pinocchio_plant`; importable from here."""
    if name == "PinocchioPlant":
        from dancempc.robot.pinocchio_plant import PinocchioPlant

        return PinocchioPlant
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
