"""Validated, frozen models of an experiment, and ``load(path)``.

Every section rejects unknown keys, NaN and infinity. Angles are radians inside; a YAML value may
be written as a string with a unit, ``"2 deg"``, ``"0.5 deg/s"`` or ``"0.03 rad"``, and is
converted on load. Errors raise :class:`~dancempc.errors.ConfigError` naming the dotted key path,
the value and what is allowed.
"""

from __future__ import annotations

import math
import re
import types
import typing
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, get_args

import yaml
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    ValidationError,
    field_validator,
    model_validator,
)

from dancempc import units, variability
from dancempc.correctors.registry import BACKEND_NAMES, BACKENDS
from dancempc.errors import ConfigError
from dancempc.modes import CorrectorMode
from dancempc.variability import Distribution

if TYPE_CHECKING:
    BackendName = str
else:
    BackendName = Literal[BACKEND_NAMES]  # the registry's names, validated as a Literal

__all__ = [
    "AdmittanceConfig",
    "ControlConfig",
    "CorrectorConfig",
    "CorrectorFaultConfig",
    "DeadbandConfig",
    "DetectorsConfig",
    "DriveConfig",
    "EstimatorConfig",
    "VqfConfig",
    "ExperimentConfig",
    "ForceMapConfig",
    "GateConfig",
    "HumanConfig",
    "ForceWindow",
    "ImuConfig",
    "IntentConfig",
    "LeadingPartnerConfig",
    "LinearPlantConfig",
    "MpcConfig",
    "OsqpSettings",
    "PaperConfig",
    "PinocchioPlantConfig",
    "PlantConfig",
    "ReferenceConfig",
    "SafetyConfig",
    "SolverConfig",
    "StepSpec",
    "dump",
    "load",
    "load_dict",
    "ticks_covering",
    "whole_ticks",
    "REPO_ROOT",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The folder above the package: the repository in a clone, site-packages once installed."""

GRAVITY_MPS2 = 9.80665
"""Standard gravity [m/s^2], as the plants use it."""
MAX_DURATION_S = 3600.0
"""Longest experiment [s]: one hour of music."""
TICK_ROUNDING = 1e-9
"""Relative slack when a time is counted in control ticks (``6.0 / 0.02`` is 300.00000000000006)."""


def ticks_covering(duration_s: float, dt_s: float) -> int:
    """Control ticks of a run ``duration_s`` long: every tick ``k dt_s < duration_s``.

    The run covers its whole duration (the last tick's command holds until ``n dt_s >=
    duration_s``) and has no tick that starts at or after its end; a duration that is a whole
    number of ticks (within :data:`TICK_ROUNDING`) gives exactly that number. At least one.
    """
    return max(1, math.ceil(duration_s / dt_s * (1.0 - TICK_ROUNDING)))


def whole_ticks(span_s: float, dt_s: float) -> int:
    """Whole control ticks in ``span_s`` (rounded down, within :data:`TICK_ROUNDING`).

    For a limit in seconds on a count of ticks ("more than ``span_s`` of failures"): a count
    above this has lasted longer than ``span_s``.
    """
    return math.floor(span_s / dt_s * (1.0 + TICK_ROUNDING))


MAX_CALIBRATION_SAMPLES = 100_000
"""Most calibration samples (N1 of eq. 10) of an estimator."""
MAX_CALIBRATION_S = 60.0
"""Longest calibration pre-roll of an experiment [s]."""
MAX_HUMAN_FORCE_N = 10_000.0
"""Largest scripted handle force [N]: far above any person (ISO/TS 15066 limits are 140-280 N)."""
MAX_HUMAN_TORQUE_NM = 1_000.0
"""Largest scripted handle torque [N m]."""

_UNIT_RE = re.compile(r"^\s*([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-zA-Z/^0-9]+)\s*$")
_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
_RATE_UNITS = {
    "rad/s": 1.0,
    "deg/s": math.pi / 180.0,
}


def _parse_unit(value: Any, units: dict[str, float], what: str) -> Any:
    if isinstance(value, str):
        match = _UNIT_RE.match(value)
        if not match or match.group(2) not in units:
            raise ValueError(
                f"{what} must be a number in SI units or a string such as "
                f"'2 {list(units)[-1]}' with a unit in {sorted(units)}"
            )
        return float(match.group(1)) * units[match.group(2)]
    return value


def _angle(value: Any) -> Any:
    return _parse_unit(value, _ANGLE_UNITS, "an angle")


def _rate(value: Any) -> Any:
    return _parse_unit(value, _RATE_UNITS, "an angular rate")


Angle = Annotated[float, BeforeValidator(_angle)]
"""An angle in [rad]; YAML may say ``"2 deg"``."""
AngularRate = Annotated[float, BeforeValidator(_rate)]
"""An angular rate in [rad/s]; YAML may say ``"0.5 deg/s"``."""
PosFloat = Annotated[float, Field(gt=0.0)]
NonNegFloat = Annotated[float, Field(ge=0.0)]
Vec3 = tuple[float, float, float]


class _CrossFieldError(ValueError):
    """Raised by a cross-field validator: which key (relative to the model), its value, the rule.

    :func:`load_dict` reports it under the key's full dotted path instead of the model's.
    """

    def __init__(self, key: str, value: Any, allowed: str) -> None:
        super().__init__(f"{key} = {value!r}: {allowed}")
        self.key = key
        self.value = value
        self.allowed = allowed


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    _renamed: ClassVar[dict[str, str]] = {}
    """Old key -> its replacement (a key given in control ticks is now in seconds)."""

    @model_validator(mode="before")
    @classmethod
    def _units(cls, data: Any) -> Any:
        """Values with a unit (``"90 deg/s"``) on keys with a unit suffix become SI (units.py)."""
        if not isinstance(data, dict):
            return data
        for old in cls._renamed:
            if old in data:
                raise _CrossFieldError(old, data[old], unknown_key_reason(old))
        return {k: units.convert(k, v) if k in cls.model_fields else v for k, v in data.items()}


# ---------------------------------------------------------------------------- reference, human


class StepSpec(_Model):
    """One figure of a routine: its name in the step library and its timing.

    The timing is ``beats`` at the routine's tempo, or ``duration_s`` if given.
    """

    step: str = Field(description="name in the step library, e.g. CCL, CCR")
    beats: PosFloat | None = Field(None, description="beats of music the step takes")
    duration_s: PosFloat | None = Field(None, description="duration [s]; overrides beats")
    scale: PosFloat = Field(1.0, description="geometric scale of the step's waypoints [-]")


class ReferenceConfig(_Model):
    """The music-timed desired path: a routine of steps and its tempo."""

    routine: list[StepSpec] = Field(min_length=1)
    tempo_bpm: PosFloat = Field(30.0, description="tempo [beats/min]")
    beats_per_step: PosFloat = Field(3.0, description="default beats of one step [-]")
    start_pose: Vec3 = Field((0.0, 0.0, 0.0), description="x [m], y [m], theta [rad]")


class ForceWindow(_Model):
    """A window of scripted handle force: trapezoid in time, fixed direction in the body frame."""

    start_s: NonNegFloat
    duration_s: PosFloat
    ramp_s: NonNegFloat = 0.0
    magnitude_n: Annotated[float, Field(ge=0.0, le=MAX_HUMAN_FORCE_N)] = Field(
        0.0, description="force [N]; at most 10 kN (no person pushes harder)"
    )
    direction: tuple[float, float] = Field((1.0, 0.0), description="body-frame x, y; normalised")
    torque_nm: Annotated[float, Field(ge=-MAX_HUMAN_TORQUE_NM, le=MAX_HUMAN_TORQUE_NM)] = Field(
        0.0, description="torque about body z at the handle, at most 1 kN m in size [N m]"
    )

    @model_validator(mode="after")
    def _check(self) -> ForceWindow:
        if 2.0 * self.ramp_s > self.duration_s + 1e-12:
            raise ValueError("ramp_s must be at most half of duration_s")
        if self.magnitude_n > 0.0 and math.hypot(*self.direction) == 0.0:
            raise ValueError("direction must be non-zero when magnitude_n > 0")
        return self


class LeadingPartnerConfig(_Model):
    """A reactive human who leads along their own path through an impedance at the handle."""

    stiffness_n_per_m: PosFloat = 150.0
    damping_ns_per_m: NonNegFloat = 40.0
    force_limit_n: PosFloat = 80.0
    offset_m: tuple[float, float] = Field((0.0, 0.0), description="their path vs robot's [m]")
    time_shift_s: float = Field(0.0, description="how far ahead of the music they lead [s]")
    scale: PosFloat = Field(1.0, description="their path = the reference scaled about its start")


class HumanConfig(_Model):
    """The person: scripted force windows, or a leading partner (who may also add windows)."""

    kind: Literal["scripted", "leading"] = "scripted"
    windows: list[ForceWindow] = Field(default_factory=list)
    leading: LeadingPartnerConfig | None = None

    @model_validator(mode="after")
    def _check(self) -> HumanConfig:
        if self.kind == "leading" and self.leading is None:
            raise ValueError("kind 'leading' needs a 'leading' section")
        return self


# ---------------------------------------------------------------------------------- robot


class DriveConfig(_Model):
    """Wheel drive geometry, limits and motor response."""

    kind: Literal["omni3", "mecanum4", "differential"] = "omni3"
    wheel_radius_m: PosFloat = 0.05
    base_radius_m: PosFloat = Field(0.20, description="omni3: wheel distance from the centre")
    half_length_m: PosFloat = Field(0.20, description="mecanum4: half wheelbase")
    half_width_m: PosFloat = Field(0.20, description="mecanum4/differential: half track")
    wheel_speed_limit_radps: PosFloat = 12.0
    wheel_accel_limit_radps2: PosFloat = 25.0
    motor_time_constant_s: NonNegFloat = 0.03


class LinearPlantConfig(_Model):
    """Parameters of the fast linear plant (per torso axis: I th'' + D th' + (K - m g l) th)."""

    torso_mass_kg: PosFloat = 20.0
    com_height_m: PosFloat = Field(0.35, description="torso CoM above the waist joint [m]")
    inertia_kgm2: Vec3 = Field((3.2, 3.2, 0.6), description="about roll, pitch, twist [kg m^2]")
    stiffness_nm_per_rad: Vec3 = Field((600.0, 600.0, 80.0))
    damping_nms_per_rad: Vec3 = Field((40.0, 40.0, 6.0))
    imu_height_m: PosFloat = Field(0.30, description="IMU above the waist joint [m]")
    handle_height_m: PosFloat = Field(0.45, description="handle above the waist joint [m]")

    @field_validator("inertia_kgm2", "stiffness_nm_per_rad")
    @classmethod
    def _positive(cls, value: Vec3) -> Vec3:
        if min(value) <= 0.0:
            raise ValueError("every component must be > 0")
        return value

    @field_validator("damping_nms_per_rad")
    @classmethod
    def _nonneg(cls, value: Vec3) -> Vec3:
        if min(value) < 0.0:
            raise ValueError("every component must be >= 0")
        return value

    @model_validator(mode="after")
    def _upright_stable(self) -> LinearPlantConfig:
        mgl = self.torso_mass_kg * GRAVITY_MPS2 * self.com_height_m
        weak = [
            a
            for a, k in zip(("roll", "pitch"), self.stiffness_nm_per_rad[:2], strict=True)
            if k <= mgl
        ]
        if weak:
            raise _CrossFieldError(
                "stiffness_nm_per_rad",
                list(self.stiffness_nm_per_rad),
                f"the {' and '.join(weak)} spring must be stiffer than m g l = torso_mass_kg x "
                f"{GRAVITY_MPS2} x com_height_m = {mgl:.1f} N m/rad, or the torso falls over",
            )
        return self


class PinocchioPlantConfig(_Model):
    """The Pinocchio plant: URDF and parameter file (relative to the experiment or repo)."""

    urdf: str = "models/dancer.urdf"
    params: str = "models/dancer.yaml"
    integrator: Literal["semi_implicit", "rk4"] = "semi_implicit"
    stiffness_nm_per_rad: Vec3 | None = Field(
        None, description="waist springs roll, pitch, twist [N m/rad]; None = the params file"
    )
    damping_nms_per_rad: Vec3 | None = Field(
        None, description="waist dampers roll, pitch, twist [N m s/rad]; None = the params file"
    )

    @field_validator("stiffness_nm_per_rad")
    @classmethod
    def _stiffness(cls, value: Vec3 | None) -> Vec3 | None:
        if value is not None and min(value) <= 0.0:
            raise ValueError("every component must be > 0")
        return value

    @field_validator("damping_nms_per_rad")
    @classmethod
    def _damping(cls, value: Vec3 | None) -> Vec3 | None:
        if value is not None and min(value) < 0.0:
            raise ValueError("every component must be >= 0")
        return value


class PlantConfig(_Model):
    """Which plant simulates the robot, and at what rate."""

    kind: Literal["pinocchio", "linear"] = "pinocchio"
    rate_hz: Annotated[float, Field(gt=0.0, le=100_000.0)] = Field(
        1000.0, description="plant integration rate, at most 100 kHz [Hz]"
    )
    linear: LinearPlantConfig = LinearPlantConfig()
    pinocchio: PinocchioPlantConfig = PinocchioPlantConfig()


class ImuConfig(_Model):
    """The IMU sensor model. Noise densities are per-sample standard deviations."""

    rate_hz: Annotated[float, Field(gt=0.0, le=10_000.0)] = Field(
        200.0, description="sample rate, at most 10 kHz [Hz]"
    )
    gyro_noise_radps: NonNegFloat = 0.002
    acc_noise_mps2: NonNegFloat = 0.02
    gyro_bias_radps: Vec3 = (0.003, -0.002, 0.001)
    acc_bias_mps2: Vec3 = (0.0, 0.0, 0.0)
    gyro_bias_walk_radps_per_sqrt_s: NonNegFloat = 0.0
    gyro_range_radps: PosFloat = Field(2000.0 * math.pi / 180.0, description="saturation [rad/s]")
    acc_range_mps2: PosFloat = Field(16.0 * 9.80665, description="saturation [m/s^2]")
    gyro_lsb_radps: NonNegFloat = Field(0.0, description="quantisation step, 0 = none")
    acc_lsb_mps2: NonNegFloat = Field(0.0, description="quantisation step, 0 = none")
    dropout_probability: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    timestamp_jitter_s: NonNegFloat = 0.0
    nan_probability: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    # Fault injection (issue 8; applied by dancempc.faults after calibration, music time).
    fault_bias_step_radps: Vec3 = Field(
        (0.0, 0.0, 0.0), description="fault: gyro bias step added from fault_bias_step_s [rad/s]"
    )
    fault_bias_step_s: NonNegFloat = Field(0.0, description="fault: music time of the step [s]")
    fault_burst_fraction: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        0.0, description="fault: share of samples lost in bursts of fault_burst_samples"
    )
    fault_burst_samples: Annotated[int, Field(ge=1)] = Field(8, description="fault: burst length")
    fault_burst_kind: Literal["nan", "drop"] = Field("nan", description="fault: NaN or missing")
    fault_garbage_fraction: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        0.0, description="fault: share of samples replaced by NaN, +-inf or huge values"
    )
    fault_saturation_start_s: NonNegFloat | None = Field(
        None, description="fault: music time the IMU is driven to full scale (a hard shove) [s]"
    )
    fault_saturation_duration_s: NonNegFloat = Field(
        0.2, description="fault: how long every axis reads +-full scale [s]"
    )
    fault_stuck_start_s: NonNegFloat | None = Field(
        None, description="fault: music time the IMU freezes (repeats its last reading) [s]"
    )
    fault_stuck_duration_s: PosFloat = Field(1.0, description="fault: how long it stays frozen [s]")

    @field_validator("gyro_range_radps", mode="before")
    @classmethod
    def _rate_unit(cls, value: Any) -> Any:
        return _rate(value)


# -------------------------------------------------------------------------- estimation, intent


class DeadbandConfig(_Model):
    """Jitter thresholds p, q, m of eq. (11) for roll, pitch, twist [rad]."""

    roll_rad: Annotated[Angle, Field(ge=0.0)] = 0.004
    pitch_rad: Annotated[Angle, Field(ge=0.0)] = 0.004
    twist_rad: Annotated[Angle, Field(ge=0.0)] = 0.006
    mode: Literal["zero", "shrink"] = "zero"


class VqfConfig(_Model):
    """Parameters of the ``vqf`` estimator: VQF's own names (snake case), defaults and units.

    D. Laidig and T. Seel, "VQF: Highly Accurate IMU Orientation Estimation with Bias Estimation
    and Magnetic Disturbance Rejection", Information Fusion 91:187-204, 2023. The values are
    passed unchanged to ``vqf.VQF`` (PyPI ``vqf``); VQF's units are kept (deg/s where VQF uses
    them) and named in each key. The twist channel's rest detection uses the same thresholds.
    """

    tau_acc_s: PosFloat = Field(
        3.0, description="VQF tauAcc: time constant of the accelerometer low-pass [s]"
    )
    motion_bias_est_enabled: bool = Field(
        True, description="VQF motionBiasEstEnabled: gyro bias estimation during motion"
    )
    rest_bias_est_enabled: bool = Field(
        True, description="VQF restBiasEstEnabled: rest detection and gyro bias estimation at rest"
    )
    bias_sigma_init_degps: PosFloat = Field(
        0.5, description="VQF biasSigmaInit: std of the initial bias estimate [deg/s]"
    )
    bias_forgetting_time_s: PosFloat = Field(
        100.0, description="VQF biasForgettingTime: bias uncertainty grows to 0.1 deg/s in [s]"
    )
    bias_clip_degps: PosFloat = Field(
        2.0, description="VQF biasClip: the bias estimate is clipped to +-this [deg/s]"
    )
    bias_sigma_motion_degps: PosFloat = Field(
        0.1, description="VQF biasSigmaMotion: in-motion bias measurement std [deg/s]"
    )
    bias_vertical_forgetting_factor: PosFloat = Field(
        0.0001, description="VQF biasVerticalForgettingFactor: vertical bias in motion [1]"
    )
    bias_sigma_rest_degps: PosFloat = Field(
        0.03, description="VQF biasSigmaRest: at-rest bias measurement std [deg/s]"
    )
    rest_min_t_s: PosFloat = Field(
        1.5, description="VQF restMinT: still this long before rest is detected [s]"
    )
    rest_filter_tau_s: PosFloat = Field(
        0.5, description="VQF restFilterTau: low-pass of the rest detection [s]"
    )
    rest_th_gyr_degps: PosFloat = Field(
        2.0, description="VQF restThGyr: gyro deviation threshold of rest [deg/s]"
    )
    rest_th_acc_mps2: PosFloat = Field(
        0.5, description="VQF restThAcc: accelerometer deviation threshold of rest [m/s^2]"
    )

    def vqf_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``vqf.VQF`` (VQF's camel-case names and units)."""
        return {
            "tauAcc": self.tau_acc_s,
            "motionBiasEstEnabled": self.motion_bias_est_enabled,
            "restBiasEstEnabled": self.rest_bias_est_enabled,
            "biasSigmaInit": self.bias_sigma_init_degps,
            "biasForgettingTime": self.bias_forgetting_time_s,
            "biasClip": self.bias_clip_degps,
            "biasSigmaMotion": self.bias_sigma_motion_degps,
            "biasVerticalForgettingFactor": self.bias_vertical_forgetting_factor,
            "biasSigmaRest": self.bias_sigma_rest_degps,
            "restMinT": self.rest_min_t_s,
            "restFilterTau": self.rest_filter_tau_s,
            "restThGyr": self.rest_th_gyr_degps,
            "restThAcc": self.rest_th_acc_mps2,
        }


class EstimatorConfig(_Model):
    """The attitude estimator (paper filter, eqs. 1-7, or VQF), twist channel, (10), (11).

    Also the sample checks (saturation, rejection, timestamps) shared by both estimators.
    """

    kind: Literal["paper", "vqf"] = Field(
        "paper",
        description="paper: the per-axis Kalman filter (eqs. 1-7); vqf: VQF 6D (the vqf package)",
    )
    q_angle: PosFloat = Field(1e-8, description="process noise of the angle [rad^2] per sample")
    q_gyro_bias: PosFloat = Field(3e-9, description="process noise of the bias [(rad/s)^2]")
    r_angle: PosFloat = Field(
        0.03,
        description="accelerometer angle noise [rad^2]; large because the base's own "
        "accelerations disturb the accelerometer (slow correction, time constant ~3 s)",
    )
    twist_leak_time_constant_s: PosFloat | None = Field(
        None,
        description="twist channel leak to zero [s]; None = no leak (a held twist stays; drift "
        "is bounded by the rest bias and re-zeroing, see docs/estimation.md)",
    )
    robot_aware_rest: StrictBool = Field(
        True,
        description="rest (VQF's rest bias estimation, the twist channel's rest) only while the "
        "base is still (odometry: no acceleration, no yaw rate): a steady torso on a moving base "
        "is not at rest",
    )
    twist_rezero: StrictBool = Field(
        True,
        description="at rest (VQF's rest detection), a twist within the dead-band is set to zero",
    )
    calibration_samples: Annotated[int, Field(ge=1, le=MAX_CALIBRATION_SAMPLES)] = Field(
        200, description="N1 of eq. (10); at most 60 s of samples in an experiment"
    )
    self_motion_compensation: StrictBool = Field(
        True,
        description="subtract the base's known acceleration from the accelerometer and the "
        "torso tilt it predicts (linearised plant) from the relative angles",
    )
    deadband: DeadbandConfig = DeadbandConfig()
    initial_bias_std_radps: PosFloat = Field(0.01, description="prior std of the gyro bias")
    euler_rates: StrictBool = Field(
        False, description="paper: False (gyro x/y rates); True: Euler-angle rates from the gyro"
    )
    vqf: VqfConfig = VqfConfig()
    max_dt_factor: PosFloat = Field(5.0, description="dt above this x nominal: not integrated")
    saturation_gyro_radps: PosFloat = Field(
        0.999 * 2000.0 * math.pi / 180.0, description="|gyro| at or above: saturated [rad/s]"
    )
    saturation_acc_mps2: PosFloat = Field(
        0.999 * 16.0 * 9.80665, description="|acc| at or above: saturated [m/s^2]"
    )
    reject_factor: Annotated[float, Field(gt=1.0)] = Field(
        2.0,
        description="a value beyond this x the saturation threshold cannot come from the "
        "sensor: rejected like a NaN (flag REJECTED)",
    )


class ForceMapConfig(_Model):
    """Eq. (12): F = F_max (1 - exp(-|th| / th_c)) sign(th), |th| clipped to th_max."""

    force_max_n: PosFloat = Field(60.0, description="F_max of the x and y force [N]")
    torque_max_nm: PosFloat = Field(8.0, description="F_max of the twist torque [N m]")
    theta_c_rad: Annotated[Angle, Field(gt=0.0)] = 0.05
    theta_c_twist_rad: Annotated[Angle, Field(gt=0.0)] = 0.08
    theta_max_rad: Annotated[Angle, Field(gt=0.0)] = 0.2


class GateConfig(_Model):
    """State judgement: dwell times and hysteresis before a force is accepted."""

    on_force_n: PosFloat = Field(4.0, description="force that starts a dwell [N]")
    off_force_n: NonNegFloat = Field(2.0, description="force below which a force is released [N]")
    on_torque_nm: PosFloat = 0.8
    off_torque_nm: NonNegFloat = 0.4
    dwell_static_s: NonNegFloat = Field(0.35, description="dwell at rest before moving [s]")
    dwell_moving_s: NonNegFloat = Field(0.10, description="dwell for x/y while stepping [s]")
    dwell_twist_s: NonNegFloat = Field(0.60, description="dwell for twist while stepping [s]")
    static_speed_mps: PosFloat = Field(0.02, description="desired speed below which 'static'")

    @model_validator(mode="after")
    def _hysteresis(self) -> GateConfig:
        if self.off_force_n > self.on_force_n:
            raise ValueError("off_force_n must be <= on_force_n (hysteresis)")
        if self.off_torque_nm > self.on_torque_nm:
            raise ValueError("off_torque_nm must be <= on_torque_nm (hysteresis)")
        return self


class AdmittanceConfig(_Model):
    """Eq. (13): F = M q'' + D q' per axis (x, y, twist)."""

    mass_kg: PosFloat = 20.0
    damping_ns_per_m: PosFloat = 150.0
    inertia_kgm2: PosFloat = 2.0
    damping_nms_per_rad: PosFloat = 20.0


class FollowingConfig(_Model):
    """Following a leading partner (dancempc.following; docs/following.md). Off by default."""

    enabled: bool = Field(
        False, description="passivity controller at the handle and the phase follower"
    )
    reserve_j: NonNegFloat = Field(
        0.5, description="energy the robot may give the person over a run, E0 [J]"
    )
    passivity_ports: Literal["joint", "split"] = Field(
        "joint",
        description="joint: one energy for the handle force and torque; split: the planar and "
        "the twist port each keep half the reserve (an estimated torque cannot pay for the "
        "planar port)",
    )
    passivity_flow: Literal["command", "measured"] = Field(
        "command",
        description="command: the observer counts the corrector's command after its own "
        "correction; measured: it counts the base's measured velocity (what the supervisor, "
        "the wheels and the motors made of it) with the lower bound F . v - dF |v| of the power "
        "(split ports)",
    )
    force_uncertainty_n: NonNegFloat = Field(
        0.0,
        description="measured: dF, the bound of the observer force's error the port stays passive "
        "for [N] (dead-band, noise, the estimate's lag)",
    )
    torque_uncertainty_nm: NonNegFloat | None = Field(
        None,
        description="measured: the twist port's bound of the torque estimate's error [N m]; "
        "None: force_uncertainty_n x the 0.25 m torque arm. Only a torque credits the twist "
        "port, so without one every radian the robot turns costs this many joules of its "
        "reserve_j / 2 (0.75 N m: 0.33 rad per run, after which the robot stops turning); 0: "
        "the torque estimate itself (below the twist dead-band the command does not depend on "
        "the torque, so a torque the dead-band hides gets no feedback to pump energy with)",
    )
    force_error_bound: Literal["fixed", "residual"] = Field(
        "fixed",
        description="measured, kalman: fixed: the passivity controller takes the force estimate "
        "within force_uncertainty_n; residual: within an online bound, force_error_gain x the "
        "largest realised error of the predicted force over force_error_window_s, never below "
        "force_uncertainty_n (dancempc.following.ForceErrorBound; the observer keeps "
        "force_uncertainty_n)",
    )
    observer_credit: Literal["nominal", "sure"] = Field(
        "nominal",
        description="measured: nominal: the observer counts every flow at force_uncertainty_n; "
        "sure: a flow into the planar port is credited only with max(0, F . v - dF_t |v|), dF_t "
        "the controller's force-error bound (residual), so the tank keeps no energy an estimate "
        "known to be that far off made up (flows out still at force_uncertainty_n)",
    )
    hand_source: Literal["kalman", "figure"] = Field(
        "kalman",
        description="the partner's hand the MPC's interaction-force objective pulls toward: "
        "kalman: the impedance estimate's (p + (F_now + D (v - v_h)) / K, gated by "
        "hand_error_fraction_max); figure (with phase_force figure): the figure fit's, "
        "sigma r(t + L) + b at the fit's lead, scale and offset with its stiffness, once the "
        "fit saw hand_window_min_s of motion (the impedance estimate's before)",
    )
    hand_window_min_s: NonNegFloat = Field(
        1.0,
        description="hand_source figure: the figure fit's hand only once its window held this "
        "much motion [s]",
    )
    hand_error_fraction_max: PosFloat | None = Field(
        None,
        description="residual: the MPC's interaction-force objective (the partner's estimated "
        "hand) only while the force-error bound is at most this fraction of the force now (a "
        "wrong force or stiffness puts the hand far off); None: always",
    )
    force_error_window_s: PosFloat = Field(
        0.5, description="residual: window of the realised errors [s]"
    )
    force_error_gain: PosFloat = Field(
        1.0, description="residual: the bound over the largest realised error [-]"
    )
    storage_max_j: NonNegFloat | None = Field(
        None,
        description="measured: the most each port keeps of the energy the person put in (an "
        "energy tank's upper bound) [J]; None: no bound",
    )
    brake_reserve: bool = Field(
        False,
        description="measured: the tank keeps the energy of braking from the command (the "
        "partner's opposing force plus dF and their estimated stiffness over the stopping "
        "distance at the wheels' sure deceleration)",
    )
    brake_force_max_n: PosFloat | None = Field(
        None,
        description="brake_reserve: the largest force the partner can put on the handle [N]; "
        "set, the braking reserve is this (plus the force errors dF_t and dF the observer "
        "counts a flow out with) x the stopping distance whatever the partner's "
        "stiffness and damping (passive with any partner whose force stays below it; the "
        "stiffness estimate is not used); None: the estimated stiffness's reserve",
    )
    brake_damping: bool = Field(
        False,
        description="brake_reserve, kalman: the braking reserve also holds the work of the "
        "partner's damping against the braking base, D (s^2 lag + s^3 / (3 a)), with D the "
        "estimate bounded as the stiffness is (brake_stiffness_sigmas of its standard deviation, "
        "counted up to the prior damping, and the largest estimate of the last "
        "brake_stiffness_memory_s); false: no damping term",
    )
    brake_stiffness_min_n_per_m: NonNegFloat = Field(
        0.0,
        description="brake_reserve: the stiffness the braking reserve assumes is at least this "
        "[N/m] (the estimate of a stiff partner can collapse while they lead away); 0: the "
        "estimate",
    )
    brake_stiffness_sigmas: NonNegFloat = Field(
        0.0,
        description="brake_reserve, kalman: the braking reserve's stiffness is at least the "
        "estimate plus this many of its standard deviations (counted up to the estimator's "
        "prior stiffness) [-]",
    )
    brake_impedance: Literal["kalman", "figure"] = Field(
        "kalman",
        description="brake_reserve: whose stiffness and damping (with their standard "
        "deviations) the braking reserve is told: kalman: the impedance estimate's; figure "
        "(with phase_force figure): the fit of the force on the known figure "
        "(dancempc.following.FigurePhase; the Kalman estimate's until its first fit), which "
        "the robot's own following does not bias",
    )
    brake_stiffness_memory_s: NonNegFloat = Field(
        0.0,
        description="brake_reserve: the braking reserve's stiffness is at least the largest "
        "estimate of the last this many seconds [s] (0: the current one)",
    )
    startup_stiffness_n_per_m: PosFloat | None = Field(
        None,
        description="start-up guard: K_max, the stiffest partner the start-up is bounded for "
        "[N/m]; until the sensed force is startup_release_force_n away from every force a hand "
        "at rest at the start could make, the robot stays within sqrt(2 startup_energy_j / "
        "K_max) of its start, stopping distance included (dancempc.following.StartupGuard); "
        "None: off",
    )
    startup_energy_j: NonNegFloat = Field(
        0.25,
        description="start-up guard: E_s, the spring energy a partner at rest at the start may "
        "take [J]",
    )
    startup_release_force_n: NonNegFloat = Field(
        8.0,
        description="start-up guard: the robot is released once the sensed force is this far "
        "from every force a hand at rest at the start could make [N] (above the sensing error)",
    )
    startup_damping_ns_per_m: NonNegFloat = Field(
        80.0,
        description="start-up guard: D_max, the largest damping of a hand at rest at the start "
        "[N s/m]",
    )
    observer_force: Literal["deadbanded", "raw", "predicted"] = Field(
        "deadbanded",
        description="force of the passivity observer and the kalman impedance estimate: the "
        "spring law of the dead-banded relative angles, or of the raw ones (sees the small "
        "forces the dead-band hides); predicted: the kalman estimate's force now (its last, "
        "impedance_delay_s old sample carried over the base's motion since; the estimate itself "
        "reads the dead-banded force)",
    )
    admittance_force: Literal["eq12", "spring", "predicted"] = Field(
        "eq12",
        description="force into the admittance: eq. (12)'s saturating map, or the torso's "
        "spring law (linear, the physical force)",
    )
    admittance_about: Literal["rest", "reference"] = Field(
        "rest",
        description="rest: the admittance's velocity is the person's whole velocity (eq. 8 "
        "blends it with the music's); reference: it is the deviation from the reference "
        "velocity (a person who does not push lets the robot keep the music's pace, the force "
        "only pays for the difference)",
    )
    phase_rate_max: Annotated[float, Field(ge=0.0, lt=1.0)] = Field(
        0.3, description="largest |ds/dt - 1| of the reference's phase [-]; 0 = music time"
    )
    phase_lead_force_n: PosFloat = Field(
        15.0, description="force along the path that asks for phase_rate_max [N]"
    )
    phase_lead_max_s: NonNegFloat = Field(1.0, description="bound of |phase - music time| [s]")
    phase_force: Literal["accepted", "predicted", "motion", "figure"] = Field(
        "accepted",
        description="the phase's force: accepted: the intent gate's accepted force (eq. 12), the "
        "phase returning to the music while the gate is released; predicted (kalman): the "
        "impedance estimate's force now, the sensor lag compensated, never released (a small "
        "force holds the phase: the partner is followed in time); motion (kalman): no force, "
        "the partner's lead estimated from their motion (the time shift at which the "
        "reference's velocity best matches the partner's over phase_window_s, "
        "dancempc.following.PartnerPhase), the phase moving toward it at phase_rate_max; "
        "figure: the partner's lead, stiffness and damping fitted to the measured force on the "
        "known figure (the partner's hand on the reference at their lead and scale, "
        "dancempc.following.FigurePhase), the phase moving toward it at phase_rate_max",
    )
    phase_window_s: PosFloat = Field(
        2.0,
        description="phase_force motion or figure: how much of the partner's motion is "
        "compared [s]",
    )
    phase_preview_s: NonNegFloat = Field(
        0.0,
        description="phase_force motion or figure: the reference is read this far ahead of "
        "the partner's estimated phase [s], the loop's own delay (sensing, torso, motors) "
        "made up by the known figure; the phase estimate itself is not changed",
    )
    damping_per_stiffness_s: NonNegFloat = Field(
        0.0,
        description="variable admittance: planar damping = max(admittance damping, this x the "
        "estimated partner stiffness) [s]; 0 = fixed damping",
    )
    damping_max_ns_per_m: PosFloat = Field(
        600.0, description="upper bound of the variable planar damping [N s/m]"
    )
    stiffness_time_constant_s: PosFloat = Field(
        0.5, description="low-pass time constant of the partner-stiffness estimate [s] (ratio)"
    )
    impedance_estimator: Literal["ratio", "kalman"] = Field(
        "ratio",
        description="the partner-stiffness estimate of the variable admittance: the ratio of "
        "low-passed force and motion changes, or the Kalman filter of the partner's impedance "
        "(dancempc.following.ImpedanceEstimator; also feeds corrector.mpc.w_force)",
    )
    impedance_delay_s: NonNegFloat = Field(
        0.12, description="kalman: lag of the spring-law force behind the handle force [s]"
    )
    impedance_forgetting_s: PosFloat = Field(
        5.0, description="kalman: time over which the impedance may change by its own size [s]"
    )
    yield_speed_mps: NonNegFloat = Field(
        0.0,
        description="no clamping: from yield_onset_n up, the command moves along the spring-law "
        "force at least at this speed x the ramp up to the supervisor's quasi-static stop force "
        "(0 = off) [m/s]",
    )
    yield_onset_n: NonNegFloat = Field(
        60.0, description="force where the minimum speed along it starts to grow [N]"
    )
    stop_yield_force_n: PosFloat = Field(
        30.0, description="during a safety stop, a handle force above this moves the robot [N]"
    )
    stop_yield_damping_ns_per_m: PosFloat = Field(
        200.0, description="damping of the stopped robot's yield to the force [N s/m]"
    )
    stop_yield_speed_mps: PosFloat = Field(
        0.25, description="speed cap of the stopped robot's yield [m/s]"
    )
    stop_yield_accel_mps2: PosFloat = Field(
        0.8, description="acceleration bound of the stopped robot's yield [m/s^2]"
    )

    @model_validator(mode="after")
    def _phase_needs_kalman(self) -> FollowingConfig:
        if self.phase_force == "motion" and self.impedance_estimator != "kalman":
            raise _CrossFieldError(
                "phase_force",
                self.phase_force,
                "needs impedance_estimator 'kalman' (the partner's motion comes from its "
                "estimate); allowed with 'ratio': accepted, predicted",
            )
        if self.brake_impedance == "figure" and self.phase_force != "figure":
            raise _CrossFieldError(
                "brake_impedance",
                self.brake_impedance,
                "needs phase_force 'figure' (the fit is the figure phase's); allowed otherwise: "
                "kalman",
            )
        if self.hand_source == "figure" and (
            self.phase_force != "figure" or self.impedance_estimator != "kalman"
        ):
            raise _CrossFieldError(
                "hand_source",
                self.hand_source,
                "needs phase_force 'figure' and impedance_estimator 'kalman' (the hand is the "
                "figure phase's fit, told the MPC where the kalman hand would be); allowed "
                "otherwise: kalman",
            )
        if self.brake_damping and not (self.brake_reserve and self.impedance_estimator == "kalman"):
            raise _CrossFieldError(
                "brake_damping",
                self.brake_damping,
                "needs brake_reserve true and impedance_estimator 'kalman' (the damping comes "
                "from its estimate); allowed otherwise: false",
            )
        return self


class IntentConfig(_Model):
    """Force map, state judgement and admittance."""

    force_map: ForceMapConfig = ForceMapConfig()
    gate: GateConfig = GateConfig()
    admittance: AdmittanceConfig = AdmittanceConfig()
    following: FollowingConfig = FollowingConfig()


# -------------------------------------------------------------------------------- correctors


class PaperConfig(_Model):
    """The paper's corrector: eq. (8) blending, (14) integration, (15) cumulative offset."""

    k1: Annotated[float, Field(ge=0.0, le=1.0)] = 0.6


class MpcConfig(_Model):
    """Receding-horizon tracker weights, limits and recovery."""

    _renamed: ClassVar[dict[str, str]] = {"max_fallback_ticks": "max_fallback_s"}

    k1: Annotated[float, Field(ge=0.0, le=1.0)] = 0.6
    horizon: Annotated[int, Field(ge=2, le=200)] = 25
    w_position: NonNegFloat = 40.0
    w_heading: NonNegFloat = 10.0
    w_velocity: NonNegFloat = 4.0
    w_accel: NonNegFloat = 0.05
    w_jerk: NonNegFloat = 0.01
    w_tilt: NonNegFloat = 0.0
    w_terminal: NonNegFloat = 80.0
    w_force: NonNegFloat = Field(
        0.0,
        description="interaction-force objective: weight of the predicted handle force, "
        "w |F_k|^2 = w K^2 |p_k - p*_k|^2 with p*_k where the estimated partner impedance "
        "predicts no force at stage k (intent.following.impedance_estimator kalman; mpc mode "
        "only) [1/N^2]",
    )
    w_force_position_max: NonNegFloat = Field(
        500.0,
        description="cap of the force objective's position weight w_force K^2 [1/m^2]; the QP "
        "carries w_position + this on the position error, the reference gets what the partner "
        "does not",
    )
    terminal_cost: Literal["weight", "dare"] = Field(
        "weight",
        description="terminal cost: w_terminal on the pose error, or the unconstrained "
        "tracker's cost-to-go from the discrete Riccati equation (python-control dare) on the "
        "pose and velocity errors (w_terminal unused)",
    )
    w_slack: PosFloat = Field(1000.0, description="L1 weight of the soft-constraint slacks")
    w_slack_quadratic: PosFloat = Field(
        1.0, description="small quadratic slack weight: every backend sees a strictly convex QP"
    )
    speed_limit_mps: PosFloat = Field(0.8, description="normal body speed limit [m/s]")
    reduced_speed_mps: PosFloat = Field(0.25, description="reduced speed near a person [m/s]")
    yaw_rate_limit_radps: PosFloat = 2.0
    use_reduced_speed: StrictBool = False
    floor: tuple[float, float, float, float] | None = Field(
        None, description="dance-floor rectangle x_min, x_max, y_min, y_max [m]"
    )
    recovery_time_constant_s: NonNegFloat = Field(0.6, description="0 = keep offset for ever")
    torso_model: StrictBool = False
    max_fallback_s: NonNegFloat = Field(
        0.06,
        description="longest run of failed solves driven on the shifted previous plan before "
        "braking (3 ticks at 50 Hz; whole ticks, rounded down) [s]",
    )
    heading_linearisation: Literal["auto", "plan", "reference", "frozen"] = Field(
        "auto",
        description="heading at which the wheel rows of stages 1..N-1 are linearised: the "
        "previous plan, the shifted reference, or the current heading (constant QP matrices); "
        "auto = frozen for daqp and osqp (a matrix update costs them a refactorisation), plan "
        "for the casadi-* backends",
    )
    velocity_state: Literal["command", "measured"] = Field(
        "command",
        description="initial velocity of the prediction: the previous command (the base is "
        "velocity controlled) or the measured velocity",
    )

    @model_validator(mode="after")
    def _consistent(self) -> MpcConfig:
        if self.reduced_speed_mps > self.speed_limit_mps:
            raise _CrossFieldError(
                "reduced_speed_mps",
                self.reduced_speed_mps,
                f"at most speed_limit_mps = {self.speed_limit_mps} m/s",
            )
        tracking = ("w_position", "w_heading", "w_velocity", "w_terminal")
        if all(getattr(self, name) == 0.0 for name in tracking):
            raise _CrossFieldError(
                "w_position",
                0.0,
                f"at least one of {', '.join(tracking)} > 0 (all are 0: the MPC would track "
                "nothing and its QP is singular)",
            )
        return self

    @field_validator("floor")
    @classmethod
    def _floor(
        cls, value: tuple[float, float, float, float] | None
    ) -> tuple[float, float, float, float] | None:
        if value is not None and (value[0] >= value[1] or value[2] >= value[3]):
            raise ValueError("floor must be x_min < x_max, y_min < y_max")
        return value


class CorrectorConfig(_Model):
    """Which corrector runs, and each one's parameters.

    ``paper_feedback`` uses ``paper.k1`` for the blend and ``mpc`` for everything else (weights,
    horizon, limits), with the offset of eq. (15): kept for ever, held over the horizon.
    """

    mode: CorrectorMode = "paper"
    paper: PaperConfig = PaperConfig()
    mpc: MpcConfig = MpcConfig()


PolishCall = Literal["auto", "python", "native"]
"""``solver.osqp.polish_call``: how the OSQP backend runs its certified polish (see
correctors.backends.polish_native)."""

POLISH_CALLS: tuple[str, ...] = get_args(PolishCall)


class OsqpSettings(_Model):
    """OSQP settings passed to ``osqp.OSQP.setup`` (unknown keys are rejected)."""

    eps_abs: PosFloat = Field(
        1e-3, description="with polish (and refine_unpolished) the result is the exact solution"
    )
    eps_rel: PosFloat = 1e-3
    max_iter: Annotated[int, Field(ge=1)] = 4000
    time_limit: NonNegFloat = Field(0.0, description="[s]; 0 = none")
    rho: PosFloat = 0.1
    adaptive_rho: StrictBool = True
    polish: StrictBool = True
    warm_start: StrictBool = True
    scaling: Annotated[int, Field(ge=0)] = 10
    check_termination: Annotated[int, Field(ge=0)] = Field(
        5, description="iterations between termination checks"
    )
    polish_refine_iter: Annotated[int, Field(ge=0)] = Field(3, description="polish refinements")
    sigma: PosFloat = Field(1e-6, description="ADMM regularisation")
    alpha: Annotated[float, Field(gt=0.0, lt=2.0)] = Field(1.6, description="ADMM relaxation")
    refine_unpolished: StrictBool = Field(
        True, description="if polish fails, iterate on at eps / 100 and polish again"
    )
    hard_first: StrictBool = Field(
        True,
        description="solve with the soft rows hard (no slacks) first; its solution is the soft "
        "QP's when its soft-row multipliers are <= w_slack, else the soft QP is solved",
    )
    hard_max_iter: Annotated[int, Field(ge=1)] = Field(
        200, description="iteration limit of the hard-first solve (then the soft QP)"
    )
    hard_eps: PosFloat = Field(
        1e-2,
        description="eps_abs = eps_rel of the hard-first ADMM (termination checked every "
        "iteration): it only finds the active set, the certified polish makes the result exact",
    )
    polish_rounds: Annotated[int, Field(ge=0)] = Field(
        25,
        description="active-set corrections of the certified polish before ADMM runs (the "
        "release of a push switches tens of rows at once: 13 rounds at N = 25)",
    )
    polish_call: PolishCall = Field(
        "auto",
        description="how the certified polish runs: python (NumPy) or native (the same rounds "
        "in one C call, compiled once and cached; constant A only, i.e. heading frozen and no "
        "floor); auto: native where a compiler is found and A is constant, else python; see "
        "dancempc.correctors.backends.polish_native",
    )


TickMapMode = Literal["numpy", "casadi", "compiled", "auto"]
"""``solver.tick_map``: how the MPC evaluates its per-tick arithmetic (see correctors.tickmap)."""

DaqpCall = Literal["auto", "python", "native"]
"""``solver.daqp_call``: how the daqp backend calls DAQP (see correctors.backends.daqp_native)."""

DaqpShift = Literal["auto", "on", "off"]
"""``solver.daqp_shift``: DAQP on the QP moved to its unconstrained minimum (see
correctors.backends.daqp_native.Shift)."""

BudgetClock = Literal["thread", "wall"]
"""What measures a solve against ``solver.time_budget_s`` (see :mod:`dancempc.clock`)."""


class SolverConfig(_Model):
    """The QP backend and its settings."""

    backend: BackendName = BACKENDS[0].name  # the registry names the default
    osqp: OsqpSettings = OsqpSettings()
    time_budget_s: PosFloat = Field(0.015, description="a solve slower than this is late [s]")
    budget_clock: BudgetClock = Field(
        "thread",
        description="what times a solve against time_budget_s: thread (the solving thread's "
        "CPU time: time the system gives to other processes does not count, so a simulation "
        "on a busy machine runs as on a quiet one) or wall (real time, preemption included: "
        "for a controller that must finish within its period in real time)",
    )
    daqp_iter_limit: Annotated[int, Field(ge=1)] = Field(
        1000, description="DAQP active-set iteration limit"
    )
    tick_map: TickMapMode = Field(
        "auto",
        description="the MPC's per-tick arithmetic: numpy; or one CasADi call (casadi: its "
        "virtual machine; compiled: C built by the system compiler, cached); auto: compiled if "
        "a compiler is found, else numpy; see dancempc.correctors.tickmap",
    )
    daqp_call: DaqpCall = Field(
        "auto",
        description="how the daqp backend calls DAQP: python (daqp.Model) or native (DAQP's C "
        "API from its released sources, compiled once and cached: the same solutions without "
        "the Python layer); auto: native if the sources and a compiler are found (make installs "
        "the sources), else python; see dancempc.correctors.backends.daqp_native",
    )
    daqp_shift: DaqpShift = Field(
        "auto",
        description="with DAQP called natively and a constant A (heading frozen, no floor): "
        "on: DAQP solves the QP moved to its unconstrained minimum (x = y - H^-1 f; the bounds "
        "moved by a sparse product), which spares it two dense products per tick (the same "
        "QP, rounded differently); off: the QP as it is; auto: on from a horizon of 50; see "
        "docs/mpc.md, Long horizons",
    )
    native_step: StrictBool = Field(
        True,
        description="with DAQP called natively, a compiled tick map and a constant A (heading "
        "frozen, no floor): the tick map, the solve and the step tail in one C "
        "call (the same numbers; the solve's time then includes the map and the tail); False: "
        "three calls from Python; see dancempc.correctors.backends.daqp_native.NativeStep",
    )


class CorrectorFaultConfig(_Model):
    """A corrector fault forced over a window of music time (fault scenarios, issue 8).

    In MPC mode the QP solution of each tick in the window is replaced through the corrector's
    ``fault_injector`` hook (so the corrector's own fallback runs); in paper mode, which has no
    solver, the corrector's output is replaced by the failed result (non-finite command).
    """

    status: Literal[
        "primal_infeasible", "dual_infeasible", "max_iter", "time_limit", "nonfinite", "late"
    ] = Field(description="OSQP failure forced; nonfinite = 'solved' with a NaN result")
    start_s: NonNegFloat = Field(description="music time of the first failed tick [s]")
    duration_s: PosFloat = Field(description="length of the failure window [s]")
    late_by_s: PosFloat = Field(0.01, description="late: solve time beyond the budget [s]")


class DetectorsConfig(_Model):
    """Frozen-IMU and divergence detection (:mod:`dancempc.detectors`, issue 15)."""

    enabled: StrictBool = Field(True, description="False: neither detector runs")
    stuck_window_s: PosFloat = Field(
        0.2, description="a sensor reading unchanged this long while the base moves is frozen [s]"
    )
    stuck_acc_span_mps2: NonNegFloat = Field(
        0.0, description="accelerometer axes within this of one reading = unchanged; 0 = exact"
    )
    stuck_gyro_span_radps: NonNegFloat = Field(
        0.0, description="gyro axes within this of one reading = unchanged; 0 = exact repeats"
    )
    stuck_excitation_mps: PosFloat = Field(
        0.02, description="the base moves: measured or commanded velocity changed by this [m/s]"
    )
    stuck_excitation_radps: PosFloat = Field(
        0.1, description="... or the yaw rate changed by this [rad/s]"
    )
    divergence_max_speed_mps: PosFloat = Field(
        10.0, description="a plant base speed above this has diverged (stop, report) [m/s]"
    )
    divergence_max_tilt_rad: Annotated[Angle, Field(gt=0.0)] = Field(
        1.0, description="a plant torso tilt above this (57 deg) has diverged [rad]"
    )


class SafetyConfig(_Model):
    """The safety supervisor between every corrector and the wheels (issue 8).

    Sources: ISO/TS 15066:2016 Annex A, Table A.2 (maximum permissible quasi-static contact force,
    hands/fingers and chest: 140 N; transient contact: twice that, A.3.3); ISO 10218-1:2011 5.6
    (reduced speed: at most 250 mm/s). The other values are design choices of dancempc, stated so.
    """

    _renamed: ClassVar[dict[str, str]] = {
        "watchdog_ticks": "watchdog_s",
        "solver_fault_ticks": "solver_fault_s",
    }

    enabled: StrictBool = Field(
        True, description="False: commands pass unchanged (measurements only)"
    )
    quasi_static_force_n: PosFloat = Field(
        140.0, description="ISO/TS 15066 Annex A Table A.2, hands/fingers and chest [N]"
    )
    quasi_static_fraction: PosFloat = Field(
        0.8, description="stop when the estimated force exceeds this x quasi_static_force_n ..."
    )
    quasi_static_time_s: PosFloat = Field(0.5, description="... for more than this long [s]")
    quasi_static_yield_speed_mps: NonNegFloat | None = Field(
        None,
        description="if set, the quasi-static timer runs only while the robot moves along the "
        "force slower than this (a force it yields to is not a clamp) [m/s]; None: always",
    )
    transient_force_n: PosFloat = Field(
        280.0, description="ISO/TS 15066 A.3.3: transient = 2 x quasi-static; stop at once [N]"
    )
    transient_lookahead_s: NonNegFloat = Field(
        0.1,
        description="design: also stop when the estimated force extrapolated by its rate "
        "over this horizon exceeds transient_force_n (the torso lags a shove) [s]; 0 = off",
    )
    transient_rate_window_s: PosFloat = Field(
        0.02,
        description="design: the force's rate for the lookahead is its change over this long "
        "(rounded to whole control ticks, at least one), so that it does not grow with "
        "control.rate_hz: a dead-band step over one 1 ms tick is not a shove [s]",
    )
    release_force_n: NonNegFloat = Field(
        20.0, description="design: a force stop releases below this estimated force [N] ..."
    )
    restart_hold_s: NonNegFloat = Field(
        1.0, description="design: ... held (and no fault, fresh commands) this long [s]"
    )
    speed_limit_mps: PosFloat = Field(
        0.8, description="design: normal body speed limit near a person [m/s]"
    )
    yaw_rate_limit_radps: PosFloat = Field(2.0, description="design: normal yaw-rate limit")
    reduced_speed_mps: PosFloat = Field(
        0.25, description="ISO 10218-1:2011 5.6 reduced speed, <= 250 mm/s [m/s]"
    )
    reduced_yaw_rate_radps: PosFloat = Field(
        1.0, description="design: reduced yaw rate (0.25 m/s at a 0.25 m handle radius) [rad/s]"
    )
    startup_reduced_s: NonNegFloat = Field(
        0.5, description="reduced speed for this long after the start (robot at rest) [s]"
    )
    reduced_after_stop_s: NonNegFloat = Field(
        2.0, description="reduced speed after a stop is released [s]"
    )
    watchdog_s: PosFloat = Field(
        0.1,
        description="no fresh finite command for longer than this -> brake (5 ticks at 50 Hz; "
        "whole ticks, rounded down) [s]",
    )
    solver_fault_s: NonNegFloat = Field(
        0.06,
        description="longest run of failed solves whose fallback may drive before the brake "
        "(3 ticks at 50 Hz; whole ticks, rounded down) [s]",
    )
    sample_timeout_s: PosFloat = Field(
        0.1, description="no usable IMU sample (finite, unsaturated) this long -> fault [s]"
    )
    imu_timeout_s: PosFloat = Field(
        0.5,
        description="no usable IMU sample this long -> stop (brake; a dead IMU link) [s]",
    )
    max_gyro_bias_radps: PosFloat = Field(
        0.05, description="design: |estimated gyro bias| above this is implausible -> fault"
    )
    max_tilt_rad: Annotated[Angle, Field(gt=0.0)] = Field(
        0.35,
        description="design: |estimated relative torso angle| above this (20 deg, beyond "
        "the springs' travel under 2 x 140 N) is implausible -> fault [rad]",
    )
    fault_hold_s: NonNegFloat = Field(
        0.5, description="a fault stays active this long after its last sign [s]"
    )
    fault_stop_s: PosFloat = Field(1.0, description="estimator fault this long -> stop [s]")
    inject: CorrectorFaultConfig | None = Field(
        None, description="fault scenarios: force a solver failure (see CorrectorFaultConfig)"
    )
    detectors: DetectorsConfig = DetectorsConfig()

    @model_validator(mode="after")
    def _ordered_limits(self) -> SafetyConfig:
        if self.reduced_speed_mps > self.speed_limit_mps:
            raise ValueError("reduced_speed_mps must be <= speed_limit_mps")
        if self.reduced_yaw_rate_radps > self.yaw_rate_limit_radps:
            raise ValueError("reduced_yaw_rate_radps must be <= yaw_rate_limit_radps")
        stop_n = self.quasi_static_fraction * self.quasi_static_force_n
        if stop_n > self.transient_force_n:
            raise ValueError(
                "quasi_static_fraction x quasi_static_force_n must be <= transient_force_n"
            )
        if self.release_force_n >= stop_n:
            raise ValueError(
                "release_force_n must be below quasi_static_fraction x "
                "quasi_static_force_n (or a stop could release under a stop force)"
            )
        return self


CompiledMode = Literal["auto", "compiled", "python"]
"""``control.compiled``: how the controller runs its arithmetic outside the MPC (issue 13)."""


class ControlConfig(_Model):
    """Control loop rate; how the controller's own arithmetic runs."""

    rate_hz: Annotated[float, Field(gt=0.0, le=10_000.0)] = Field(
        50.0, description="control rate, at most 10 kHz [Hz]"
    )
    compiled: CompiledMode = Field(
        "auto",
        description="the controller's arithmetic outside the MPC: python; or compiled, C built "
        "by the system compiler and cached: a tick's IMU samples (the paper estimator, its rest "
        "detector, the stuck-IMU detector; dancempc.sample_path) and, without partner following, "
        "the angles to the human velocity (dead-band, force map, state judgement, admittance; "
        "dancempc.tick_front), the Python code for what they do not cover; auto: compiled if a "
        "compiler is found, else python",
    )


# -------------------------------------------------------------------------------- experiment


class ExperimentConfig(_Model):
    """One experiment: robot, routine, human, sensor, estimator, corrector and solver."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    seed: Annotated[int, Field(ge=0)] = 0
    duration_s: Annotated[float, Field(gt=0.0, le=MAX_DURATION_S)] | None = Field(
        None,
        description="default: the routine's length; at least one control tick, at most 1 h [s]",
    )
    control: ControlConfig = ControlConfig()
    plant: PlantConfig = PlantConfig()
    drive: DriveConfig = DriveConfig()
    imu: ImuConfig = ImuConfig()
    estimator: EstimatorConfig = EstimatorConfig()
    intent: IntentConfig = IntentConfig()
    reference: ReferenceConfig
    human: HumanConfig = HumanConfig()
    corrector: CorrectorConfig = CorrectorConfig()
    solver: SolverConfig = SolverConfig()
    safety: SafetyConfig = SafetyConfig()
    variability: dict[str, Distribution] = Field(
        default_factory=dict,
        description="dotted key -> distribution drawn per seed (filled on load from inline "
        "distributions; see dancempc.variability)",
    )
    expect: dict[str, Any] = Field(
        default_factory=dict, description="what must hold (checked by tests), free-form"
    )
    base_dir: str | None = Field(None, description="set on load: the YAML file's folder")

    @model_validator(mode="after")
    def _rates(self) -> ExperimentConfig:
        control = self.control.rate_hz
        for key, rate, of, base in (
            ("plant.rate_hz", self.plant.rate_hz, "control.rate_hz", control),
            ("imu.rate_hz", self.imu.rate_hz, "control.rate_hz", control),
            ("plant.rate_hz", self.plant.rate_hz, "imu.rate_hz", self.imu.rate_hz),
        ):
            ratio = rate / base
            if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
                raise _CrossFieldError(
                    key, rate, f"an integer multiple (1, 2, ...) of {of} = {base:g} Hz"
                )
        return self

    @model_validator(mode="after")
    def _bounded(self) -> ExperimentConfig:
        duration = self.duration_s if self.duration_s is not None else self.routine_length_s
        if duration < self.dt_s * (1.0 - 1e-9):
            key = "duration_s" if self.duration_s is not None else "reference.routine"
            raise _CrossFieldError(
                key,
                duration,
                f"at least one control tick, 1 / control.rate_hz = {self.dt_s:.6g} s",
            )
        if duration > MAX_DURATION_S:
            raise _CrossFieldError(
                "reference.routine",
                f"{duration:.6g} s long",
                f"at most {MAX_DURATION_S:.0f} s (set duration_s or a shorter routine)",
            )
        calibration_s = self.estimator.calibration_samples / self.imu.rate_hz
        if calibration_s > MAX_CALIBRATION_S:
            raise _CrossFieldError(
                "estimator.calibration_samples",
                self.estimator.calibration_samples,
                f"at most {MAX_CALIBRATION_S:.0f} s of samples at imu.rate_hz = "
                f"{self.imu.rate_hz} Hz ({int(MAX_CALIBRATION_S * self.imu.rate_hz)})",
            )
        return self

    @property
    def routine_length_s(self) -> float:
        """Length of the reference routine [s] (``beats * 60 / tempo_bpm`` or ``duration_s``)."""
        ref = self.reference
        beat_s = 60.0 / ref.tempo_bpm
        return sum(
            s.duration_s if s.duration_s is not None else (s.beats or ref.beats_per_step) * beat_s
            for s in ref.routine
        )

    @property
    def dt_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.control.rate_hz

    def resolve_path(self, path: str) -> Path:
        """Resolve a file path given in the config.

        Absolute; else next to the YAML, in the working directory, or shipped in the package
        (``models/dancer.urdf`` is, see :mod:`dancempc.resources`), first match wins.
        """
        candidate = Path(path)
        if candidate.is_absolute():
            return candidate
        bases = [Path(self.base_dir)] if self.base_dir else []
        bases.append(Path.cwd())
        for base in bases:
            if (base / candidate).exists():
                return (base / candidate).resolve()
        from dancempc.resources import package_file

        shipped = package_file(candidate)
        if shipped is not None:
            return shipped
        return (bases[0] / candidate).resolve()

    def with_updates(self, updates: dict[str, Any]) -> ExperimentConfig:
        """Return a validated copy with dotted-key updates, e.g. ``{"corrector.mode": "mpc"}``."""
        data = self.model_dump(mode="python")
        for key, value in updates.items():
            set_path(data, key, value)
        return load_dict(data, source=f"{self.name} (updated)")


# ------------------------------------------------------------------------------------ loading


class _UniqueKeyLoader(yaml.SafeLoader):
    """A SafeLoader that rejects duplicate mapping keys."""


def _construct_mapping(
    loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: StrictBool = False
) -> Any:
    seen: set[Any] = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark
            )
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
    _construct_mapping,
)


def set_path(data: dict[str, Any], key: str, value: Any) -> None:
    """Set ``data[a][b][c] = value`` for ``key = "a.b.c"``; list items by index (``routine.0``).

    Raises
    ------
    ConfigError
        If a part of the path does not exist in ``data``.
    """
    parts = key.split(".")
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        node = _child(node, part, ".".join(parts[: i + 1]))
    last = parts[-1]
    if isinstance(node, list):
        index = _index(node, last, key)
        node[index] = value
    elif isinstance(node, dict) and last in node:
        node[last] = value
    else:
        raise ConfigError([(key, value, unknown_key_reason(key))])


def unknown_key_reason(key: str) -> str:
    """Why a dotted key is not in the configuration: it was replaced (naming by what), or none."""
    head, _, last = key.rpartition(".")
    for model in _all_models():
        new = model._renamed.get(last)
        if new is not None:
            prefix = f"{head}." if head else ""
            return (
                f"replaced by {prefix}{new} [s] (the same behaviour at every control rate): "
                f"{new} = {last} / control.rate_hz"
            )
    return "no such key in the experiment configuration"


def _all_models() -> list[type[_Model]]:
    found, todo = [], list(_Model.__subclasses__())
    while todo:
        model = todo.pop()
        found.append(model)
        todo += model.__subclasses__()
    return found


def get_path(data: dict[str, Any], key: str) -> Any:
    """Return ``data[a][b][c]`` for ``key = "a.b.c"``; raise ConfigError naming a missing key."""
    node: Any = data
    parts = key.split(".")
    for i, part in enumerate(parts):
        node = _child(node, part, ".".join(parts[: i + 1]))
    return node


def _child(node: Any, part: str, so_far: str) -> Any:
    if isinstance(node, list):
        return node[_index(node, part, so_far)]
    if isinstance(node, dict) and part in node:
        child = node[part]
        if child is None:
            raise ConfigError([(so_far, None, "section is not set in this experiment")])
        return child
    raise ConfigError([(so_far, None, unknown_key_reason(so_far))])


def _index(node: list[Any], part: str, key: str) -> int:
    try:
        index = int(part)
    except ValueError:
        raise ConfigError([(key, part, "a list index (integer)")]) from None
    if not -len(node) <= index < len(node):
        raise ConfigError([(key, index, f"a list index in [0, {len(node) - 1}]")])
    return index


class _Section:
    """Stands for a whole section's mapping in an error message (its key names it)."""

    def __repr__(self) -> str:
        return "{...}"


def _problems(error: ValidationError) -> list[tuple[str, Any, str]]:
    problems = []
    for item in error.errors():
        key = ".".join(str(p) for p in item["loc"]) or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        value = item.get("input")
        cause = (item.get("ctx") or {}).get("error")
        if isinstance(value, dict):  # a whole section (a model's own check): not its contents
            value = _Section()
        if isinstance(cause, _CrossFieldError):
            key = cause.key if key == "(top level)" else f"{key}.{cause.key}"
            value, message = cause.value, cause.allowed
        elif item["type"] == "extra_forbidden":
            message = "unknown key (not part of the schema; check the spelling)"
        elif item["type"] == "bool_type":
            message = "true or false (a YAML boolean; a string such as 'no' is not one)"
        elif item["type"] == "finite_number":
            message = "must be a finite number (NaN and infinity are not allowed)"
        elif isinstance(item.get("input"), str) and item["loc"]:
            hint = units.units_help(str(item["loc"][-1]))
            if hint is None and len(item["loc"]) > 1:  # an element of a vector key
                hint = units.units_help(str(item["loc"][-2]))
            if hint is not None:
                message = f"{message}; expected {hint}"
        problems.append((key, value, message))
    return problems


def load_dict(
    data: Any, source: str | None = None, base_dir: str | None = None
) -> ExperimentConfig:
    """Validate a mapping into an :class:`ExperimentConfig`.

    Raises
    ------
    ConfigError
        Naming each bad key path, its value and what is allowed.
    """
    if not isinstance(data, dict):
        raise ConfigError([("(top level)", type(data).__name__, "a mapping of sections")], source)
    if base_dir is not None:
        data = {**data, "base_dir": base_dir}
    data, _, problems = variability.extract(data)
    if problems:
        raise ConfigError(problems, source)
    try:
        config = ExperimentConfig.model_validate(data)
    except ValidationError as error:
        raise ConfigError(_problems(error), source) from None
    if config.variability:
        problems = variability.check_keys(dict(config.variability))
        problems = problems or variability.support_problems(config)
        if problems:
            raise ConfigError(problems, source)
    return config


MAX_YAML_BYTES = 1_000_000
"""Largest YAML file :func:`read_yaml` reads [bytes] (an experiment is a few kB)."""
MAX_YAML_DEPTH = 64
"""Deepest nesting of mappings and lists :func:`read_yaml` accepts (the schema needs 6)."""
MAX_YAML_NODES = 100_000
"""Most nodes a YAML document may have once every alias is expanded (a few hundred in practice)."""


class _BoundedLoader(_UniqueKeyLoader):
    """A :class:`_UniqueKeyLoader` whose cost is bounded before any Python object is built.

    The composer's nesting depth is limited while it composes, and the composed node graph is
    measured with every alias expanded (each shared node counted once per use, in time linear in
    the number of distinct nodes) before construction, so an alias bomb ("billion laughs") or a
    recursive anchor is refused instead of expanded.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise _YamlLimitError(
                    f"nesting deeper than {MAX_YAML_DEPTH} levels",
                    f"at most {MAX_YAML_DEPTH} levels of nested mappings and lists",
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


class _YamlLimitError(Exception):
    """A YAML document exceeds one of the limits of :class:`_BoundedLoader`."""

    def __init__(self, found: str, allowed: str) -> None:
        super().__init__(found)
        self.found = found
        self.allowed = allowed


_RECURSIVE = ("a recursive alias", "no alias (*name) inside the anchor (&name) it refers to")


def _expanded_size(root: yaml.Node) -> int:
    """Number of nodes of ``root`` with every alias expanded; raise on a cycle or the limit."""
    sizes: dict[int, int] = {}
    on_path: set[int] = set()
    # Iterative post-order walk: (node, children pushed?).
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, expanded = stack.pop()
        key = id(node)
        if expanded:
            on_path.discard(key)
            total = 1 + sum(sizes[id(child)] for child in _children(node))
            if total > MAX_YAML_NODES:
                raise _YamlLimitError(
                    f"more than {MAX_YAML_NODES:,} nodes with its aliases expanded",
                    f"at most {MAX_YAML_NODES:,} values, mappings and lists with every alias "
                    "(*name) expanded",
                )
            sizes[key] = total
            continue
        if key in sizes:
            continue
        if key in on_path:
            raise _YamlLimitError(*_RECURSIVE)
        on_path.add(key)
        stack.append((node, True))
        for child in _children(node):
            if id(child) in on_path:
                raise _YamlLimitError(*_RECURSIVE)
            if id(child) not in sizes:
                stack.append((child, False))
    return sizes[id(root)]


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [part for pair in node.value for part in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _decode(raw: bytes, path: Path) -> str:
    """UTF-8 text (a UTF-8 byte-order mark is allowed); anything else is a ConfigError."""
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as error:
        hint = ""
        if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
            hint = " (it looks like UTF-16)"
        raise ConfigError(
            [
                (
                    "(encoding)",
                    f"byte 0x{raw[error.start]:02x} at offset {error.start}",
                    f"a UTF-8 text file{hint}; save it as UTF-8",
                )
            ],
            str(path),
        ) from None


def read_yaml(path: str | Path) -> Any:
    """Read a YAML file, rejecting duplicate keys; errors become ConfigError naming the file.

    The cost is bounded: at most :data:`MAX_YAML_BYTES` bytes are read, the text must be UTF-8,
    nesting is limited to :data:`MAX_YAML_DEPTH` levels and the document, aliases expanded, to
    :data:`MAX_YAML_NODES` nodes.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError([("(file)", str(path), "an existing YAML file")], str(path))
    try:
        with path.open("rb") as handle:
            raw = handle.read(MAX_YAML_BYTES + 1)
    except OSError as error:
        raise ConfigError(
            [("(file)", str(path), f"a readable file ({error.strerror})")], str(path)
        ) from None
    if len(raw) > MAX_YAML_BYTES:
        raise ConfigError(
            [
                (
                    "(file)",
                    f"{path.stat().st_size:,} bytes",
                    f"a YAML file of at most {MAX_YAML_BYTES:,} bytes",
                )
            ],
            str(path),
        )
    text = _decode(raw, path)
    try:
        # the reader checks every character as it is made (a control character raises here)
        loader = _BoundedLoader(text)
    except yaml.YAMLError as error:
        raise ConfigError([("(yaml)", str(path), f"valid YAML: {error}")], str(path)) from None
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node)
        return loader.construct_document(node)
    except _YamlLimitError as error:
        raise ConfigError([("(yaml)", error.found, error.allowed)], str(path)) from None
    except yaml.YAMLError as error:
        raise ConfigError([("(yaml)", str(path), f"valid YAML: {error}")], str(path)) from None
    except RecursionError:
        raise ConfigError(
            [("(yaml)", "nesting too deep", f"at most {MAX_YAML_DEPTH} levels")], str(path)
        ) from None
    finally:
        loader.dispose()


def load(path: str | Path) -> ExperimentConfig:
    """Load and validate an experiment YAML file.

    Relative file paths inside it (URDF, parameters) resolve against the file's folder first.
    """
    path = Path(path)
    return load_dict(read_yaml(path), source=str(path), base_dir=str(path.resolve().parent))


_DUMPER: Any = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
"""libyaml's emitter where PyYAML has it (the same text as PyYAML's own, about 4x faster; a
compare writes one config.yaml per mode)."""


def dump(config: ExperimentConfig) -> str:
    """Serialise a config to YAML that :func:`load` accepts unchanged."""
    data = config.model_dump(mode="json", exclude={"base_dir"})
    return yaml.dump(data, Dumper=_DUMPER, sort_keys=False)


def _type_name(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is Literal:
        return " or ".join(repr(a) for a in args)
    if origin is Annotated:
        return _type_name(args[0])
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_type_name(a) for a in args)
    if origin in (list, tuple):
        inner = ", ".join(_type_name(a) for a in args if a is not Ellipsis)
        return f"{origin.__name__}[{inner}]"
    if annotation is type(None):
        return "null"
    return getattr(annotation, "__name__", str(annotation))


def _models_in(annotation: Any) -> list[tuple[type[BaseModel], str]]:
    """Pydantic models reachable in an annotation, with a key suffix ('' or '[]')."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [(annotation, "")]
    origin = typing.get_origin(annotation)
    found: list[tuple[type[BaseModel], str]] = []
    for arg in typing.get_args(annotation):
        for model, suffix in _models_in(arg):
            found.append((model, "[]" if origin is list else suffix))
    return found


def config_reference() -> str:
    """Markdown: units, every configuration key (path, type, default, description), steps."""
    from dancempc.config_docs import FIELD_DOCS

    rows = [_units_table(), "", "| key | type | default | description |", "|---|---|---|---|"]

    def walk(model: type[BaseModel], prefix: str) -> None:
        for name, info in model.model_fields.items():
            if name == "base_dir":
                continue
            key = f"{prefix}{name}"
            nested = _models_in(info.annotation)
            if nested:
                sub, suffix = nested[0]
                if suffix or info.is_required() or info.default is None:
                    if info.is_required():
                        shown = "(required)"
                    elif info.default_factory is not None:
                        shown = f"`{info.default_factory()!r}`"  # type: ignore[call-arg]
                    else:
                        shown = "`None`"
                    nullable = "" if info.is_required() or suffix else " or null"
                    rows.append(
                        f"| `{key}` | {'list of ' if suffix else ''}{sub.__name__}{nullable} | "
                        f"{shown} | "
                        f"{(info.description or sub.__doc__ or '').splitlines()[0]} |"
                    )
                walk(sub, f"{key}{suffix}.")
                continue
            if info.is_required():
                default = "(required)"
            elif info.default_factory is not None:
                default = repr(info.default_factory())  # type: ignore[call-arg]
            else:
                default = repr(info.default)
            text = info.description or FIELD_DOCS.get(f"{model.__name__}.{name}", "")
            description = text.replace("|", "\\|")
            type_name = _type_name(info.annotation).replace("|", "\\|")
            rows.append(f"| `{key}` | {type_name} | `{default}` | {description} |")

    walk(ExperimentConfig, "")
    rows += ["", _step_table()]
    return "\n".join(rows)


def _units_table() -> str:
    """Which keys accept a unit: every key ending in one of these suffixes (dancempc.units)."""
    lines = [
        "Values in SI units and radians. A key whose name ends in one of these suffixes also "
        'accepts a string with a unit, e.g. `"90 deg/s"` or `"250 ms"` (vectors: per '
        "element); other keys take plain numbers.",
        "",
        "| suffix | SI unit | also accepted |",
        "|---|---|---|",
    ]
    for suffix, table in units.SUFFIX_UNITS.items():
        si, *others = list(table)
        lines.append(f"| `_{suffix}` | {si} | {', '.join(others) or '—'} |")
    return "\n".join(lines)


def _step_table() -> str:
    """The step library (``reference.routine[].step``): name, waypoints, where the step ends."""
    from dancempc.reference import STEP_LIBRARY, STEP_NAMES

    lines = [
        "Step library (`reference.routine[].step`); where each step ends, in its own frame:",
        "",
        "| step | figure | waypoints | x [m] | y [m] | heading [deg] |",
        "|---|---|---|---|---|---|",
    ]
    for name, points in STEP_LIBRARY.items():
        x, y, th = (float(v) for v in points[-1])
        heading = round(math.degrees(th)) or 0  # no "-0"
        lines.append(
            f"| `{name}` | {STEP_NAMES.get(name, '')} | {len(points)} | {x:.2f} | {y:.2f} | "
            f"{heading} |"
        )
    return "\n".join(lines)


README_START = "<!-- config-reference:start -->"
README_END = "<!-- config-reference:end -->"


def update_readme(path: str | Path) -> bool:
    """Rewrite the configuration reference between the README's markers; True if it changed.

    Written to a temporary file and renamed (:func:`dancempc.docblock.replace_block`).
    """
    from dancempc.docblock import replace_block

    return replace_block(path, README_START, README_END, config_reference())


if __name__ == "__main__":  # pragma: no cover - documentation helper
    import sys

    if len(sys.argv) > 2 and sys.argv[1] == "--readme":
        update_readme(sys.argv[2])
    else:
        sys.stdout.write(config_reference() + "\n")
