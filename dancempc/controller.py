"""The control tick as one object: ``Controller(config, plant_model)``.

The same object runs in simulation (:func:`dancempc.simulate.run`) and on a robot. Its life:

1. ``Controller(config, plant_model)``: builds the estimator, calibration, dead-band, force map,
   state judgement, admittance, corrector and safety supervisor of the experiment. The plant
   model gives only its torso linearisation (:class:`PlantModel`), used by self-motion
   compensation, the MPC's torso model and the supervisor's spring-law force.
2. :meth:`Controller.calibrate`: while the robot stands still and untouched, feed IMU samples
   until it returns True: the first N1 finite samples give the gyro offset (as an IMU driver
   zeroes its gyro at start-up), the next N1 attitude estimates the baseline (eq. 10).
3. Every control period ``dt = 1 / control.rate_hz``: :meth:`Controller.observe` each IMU
   sample that arrived since the last tick (time order), then :meth:`Controller.tick` with the
   music time ``t_k = k dt`` and the base's odometry. The tick: relative angles (10) ->
   self-motion compensation (optional) -> dead-band (11) -> force map (12) -> state judgement ->
   admittance (13) -> corrector (paper or MPC) -> safety supervisor. It returns a
   :class:`Command` (finite, within the drive's limits) carrying a :class:`TickRecord`, the
   tick's log row; :data:`TICK_COLUMNS` names its columns and units.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field, fields
from typing import Any, Protocol

import numpy as np

from dancempc import faults
from dancempc.config import ExperimentConfig
from dancempc.correctors.base import Corrector, CorrectorInput
from dancempc.correctors.paper import PaperCorrector
from dancempc.correctors.status import SolverStatus
from dancempc.detectors import StuckImuDetector
from dancempc.errors import DanceMpcError
from dancempc.estimate import make_estimator
from dancempc.estimation import (
    AttitudeEstimator,
    Calibration,
    deadband,
    deadband_vector,
)
from dancempc.floats import FLOAT64, all_finite, peak_abs_list, three_floats
from dancempc.following import (
    HAND_STIFFNESS_MIN_N_PER_M,
    BrakingStiffness,
    FigurePhase,
    ForceErrorBound,
    ImpedanceEstimator,
    PartnerPhase,
    PassivityController,
    PhaseFollower,
    StartupGuard,
    StiffnessEstimator,
    compliant_stop,
    sure_deceleration_mps2,
    wheel_guard,
    yield_to_force,
)
from dancempc.intent import Admittance, ForceMap, IntentGate
from dancempc.jit import built
from dancempc.reference import Reference, build_reference
from dancempc.robot.drive import Drive, rotation_world_to_body
from dancempc.robot.plants import plant_model
from dancempc.safety import SafetyEvent, SafetyInput, SafetySupervisor
from dancempc.sample_path import make_sample_path
from dancempc.selfmotion import SelfMotionModel
from dancempc.tick_front import TickFront
from dancempc.types import BaseState, ImuSample

__all__ = [
    "TICK_COLUMNS",
    "Column",
    "Command",
    "Controller",
    "PlantModel",
    "TickRecord",
    "column_field",
    "columns_of",
    "make_corrector",
    "plant_model",
    "record_row",
]

log = logging.getLogger(__name__)

_NO_FORCE = np.zeros(3)
"""The world-frame forces' stand-in when following is off (nothing reads them then)."""
_NO_FORCE.flags.writeable = False


class PlantModel(Protocol):
    """What the controller needs of a model of the robot: the torso linearised about upright."""

    def linearize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous torso model about upright: ``(A, B_accel, B_force)``.

        States (roll, pitch, twist) [rad] and rates [rad/s]; inputs the base's body acceleration
        (ax, ay [m/s^2], alpha [rad/s^2]) and the handle force (fx, fy [N], tz [N m]).
        """


# ------------------------------------------------------------------------------ the log row


@dataclass(frozen=True)
class Column:
    """One column of the log: its name (the unit is its suffix), unit and meaning."""

    name: str
    unit: str
    description: str


def column_field(names: str, units: str, description: str) -> Any:
    """A record field with its log columns: space-separated names and units (one unit: all)."""
    name_list, unit_list = names.split(), units.split()
    if len(unit_list) == 1:
        unit_list = unit_list * len(name_list)
    assert len(name_list) == len(unit_list), names
    return field(
        metadata={
            "columns": tuple(
                Column(n, u, description) for n, u in zip(name_list, unit_list, strict=True)
            )
        }
    )


@dataclass(slots=True)  # not frozen: a frozen __init__ costs 2x (issue 13)
class TickRecord:
    """What one control tick saw and decided: one row of the log (world frame unless named).

    Each field's columns (names, units, meaning) are in :data:`TICK_COLUMNS`; vector fields are
    (3,) float arrays, one column per component.
    """

    t_s: float = column_field("t_s", "s", "music time of the tick")
    pose: np.ndarray = column_field("x_m y_m theta_rad", "m m rad", "measured base pose (odometry)")
    velocity: np.ndarray = column_field(
        "vx_mps vy_mps omega_radps", "m/s m/s rad/s", "measured base velocity"
    )
    pose_desired: np.ndarray = column_field(
        "x_des_m y_des_m theta_des_rad", "m m rad", "music-timed desired pose"
    )
    pose_ref: np.ndarray = column_field(
        "x_ref_m y_ref_m theta_ref_rad", "m m rad", "corrected reference pose being tracked"
    )
    cmd: np.ndarray = column_field(
        "vx_cmd_mps vy_cmd_mps omega_cmd_radps", "m/s m/s rad/s", "command sent (after safety)"
    )
    angles: np.ndarray = column_field(
        "roll_rad pitch_rad twist_rad", "rad", "estimated torso angles (before calibration)"
    )
    relative: np.ndarray = column_field(
        "roll_rel_rad pitch_rel_rad twist_rel_rad",
        "rad",
        "relative torso angles (eq. 10, self-motion, dead-band eq. 11)",
    )
    force_est: np.ndarray = column_field(
        "force_x_n force_y_n torque_z_nm", "N N N*m", "estimated human force (eq. 12), body"
    )
    force_spring: np.ndarray = column_field(
        "spring_force_x_n spring_force_y_n spring_torque_z_nm",
        "N N N*m",
        "handle force by the linearised spring law (the supervisor's force), body",
    )
    force_accepted: np.ndarray = column_field(
        "accepted_x_n accepted_y_n accepted_z_nm",
        "N N N*m",
        "force accepted by state judgement, body",
    )
    q_human_body: np.ndarray = column_field(
        "qh_x_mps qh_y_mps qh_z_radps", "m/s m/s rad/s", "admittance velocity (eq. 13), body"
    )
    active: np.ndarray = column_field(
        "active_x active_y active_z", "1", "state judgement accepts the axis (1) or not (0)"
    )
    wheel_speed_ratio_max: float = column_field(
        "wheel_speed_ratio_max", "1", "largest |commanded wheel speed| / limit"
    )
    wheel_accel_ratio_max: float = column_field(
        "wheel_accel_ratio_max", "1", "largest |commanded wheel acceleration| / limit"
    )
    demand_speed_ratio_max: float = column_field(
        "demand_speed_ratio_max", "1", "the corrector's wheel-speed demand / limit, pre-safety"
    )
    demand_accel_ratio_max: float = column_field(
        "demand_accel_ratio_max", "1", "the corrector's wheel-accel demand / limit, pre-safety"
    )
    solve_time_s: float = column_field(
        "solve_time_s", "s", "corrector solve time, on solver.budget_clock (default thread CPU)"
    )
    solver_status: SolverStatus = column_field(
        "solver_status", "-", "corrector status (SolverStatus)"
    )
    iterations: int = column_field("iterations", "1", "solver iterations")
    fallback: str = column_field(
        "fallback", "-", "corrector fallback: '', shifted_plan, brake, ..."
    )
    safety_state: str = column_field("safety_state", "-", "supervisor mode[:reason+reason]")


def columns_of(record_type: type) -> tuple[tuple[str, tuple[Column, ...]], ...]:
    """``(field name, its columns)`` of a record dataclass, in field order."""
    return tuple((f.name, f.metadata["columns"]) for f in fields(record_type))


TICK_COLUMNS: tuple[Column, ...] = tuple(c for _, cols in columns_of(TickRecord) for c in cols)
"""Every column of a :class:`TickRecord`, in order; the name's suffix is the unit."""

STRING_FIELDS = frozenset({"solver_status", "fallback", "safety_state"})
"""Fields of :class:`TickRecord` that hold text."""


def record_row(record: Any) -> list[Any]:
    """The values of a record in column order (vectors flattened; texts as ``str``)."""
    out: list[Any] = []
    for name, cols in columns_of(type(record)):
        value = getattr(record, name)
        if len(cols) > 1:
            out.extend(float(v) for v in value)
        elif name in STRING_FIELDS:
            out.append(str(value))
        else:
            out.append(value)
    return out


@dataclass(slots=True)  # not frozen: a frozen __init__ costs 2x (issue 13)
class Command:
    """The controller's decision for one tick, for the drive.

    Attributes
    ----------
    t_s
        Music time of the tick [s].
    velocity_world
        (vx [m/s], vy [m/s], omega [rad/s]), world frame, after the safety supervisor: finite
        and within the drive's limits.
    wheel_speeds_radps
        The same command as wheel speeds at :attr:`theta_rad` [rad/s].
    theta_rad
        The base heading the command was computed at [rad].
    mode
        The supervisor's mode: ``normal``, ``reduced``, ``stop`` or ``disabled``.
    record
        The tick's log row.
    """

    t_s: float
    velocity_world: np.ndarray
    wheel_speeds_radps: np.ndarray
    theta_rad: float
    mode: str
    record: TickRecord

    @property
    def velocity_body(self) -> np.ndarray:
        """(vx [m/s], vy [m/s], omega [rad/s]) in the body frame at :attr:`theta_rad`."""
        return rotation_world_to_body(self.theta_rad) @ self.velocity_world


# ------------------------------------------------------------------------------- factories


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


def _float_copy(value: Any) -> np.ndarray:
    """``np.array(value, dtype=float)``: a float64 array's copy without the conversion."""
    if type(value) is np.ndarray and value.dtype is FLOAT64:
        return value.copy()
    return np.array(value, dtype=float)


def _vec3(value: Any) -> bool:
    """A float64 (3,) array (whose ``tolist`` is its three floats)."""
    return type(value) is np.ndarray and value.dtype is FLOAT64 and value.shape == (3,)


class _GyroZero:
    """Gyro offset from the mean of the first ``n`` finite still samples, then subtracted."""

    def __init__(self, n: int) -> None:
        self._n = n
        self._sum = np.zeros(3)
        self._count = 0
        self.offset_radps = np.zeros(3)
        self.offset_values = (0.0, 0.0, 0.0)
        """:attr:`offset_radps` as floats (the per-sample path subtracts them one by one)."""

    @property
    def done(self) -> bool:
        return self._count >= self._n

    def add(self, sample: ImuSample) -> None:
        if np.isfinite(sample.gyro_radps).all():
            self._sum += sample.gyro_radps
            self._count += 1
            if self.done:
                self.offset_radps = self._sum / self._count
                x, y, z = self.offset_radps.tolist()
                self.offset_values = (x, y, z)

    def apply(self, sample: ImuSample) -> ImuSample:
        # the constructor, not dataclasses.replace (the same sample, a third of the time)
        return ImuSample(
            sample.t_s,
            sample.gyro_radps - self.offset_radps,
            sample.acc_mps2,
            sample.base_yaw_rate_radps,
            sample.base_accel_body_mps2,
        )


# ------------------------------------------------------------------------------ the controller


class Controller:
    """One experiment's controller: IMU samples and odometry in, a bounded command out.

    Parameters
    ----------
    config
        A validated experiment (its estimator, intent, corrector, solver, drive and safety
        sections; ``safety.inject`` wraps the corrector in its fault).
    plant_model
        Gives the torso linearisation once (:class:`PlantModel`; any simulation plant does).
    corrector
        Use this corrector instead of building the one the config names (tests, fault
        injection).
    """

    def __init__(
        self,
        config: ExperimentConfig,
        plant_model: PlantModel,
        corrector: Corrector | None = None,
    ) -> None:
        self.config = config
        self.dt_s = dt = config.dt_s
        self.reference = build_reference(config.reference)
        self.drive = Drive(config.drive)
        est = config.estimator
        self._estimator = make_estimator(est.kind, est, 1.0 / config.imu.rate_hz)
        self._paper_estimator = (
            self._estimator if isinstance(self._estimator, AttitudeEstimator) else None
        )
        """The estimator when it is the paper's (its per-sample path takes floats), else None."""
        self._calibration = Calibration(est.calibration_samples)
        self._gyro_zero = _GyroZero(est.calibration_samples)
        self._thresholds = np.array(
            [est.deadband.roll_rad, est.deadband.pitch_rad, est.deadband.twist_rad]
        )
        self._deadband_mode = est.deadband.mode
        deadband(np.zeros(3), self._thresholds, self._deadband_mode)  # checks them once
        self._threshold_list = self._thresholds.tolist()
        self._force_map = ForceMap(config.intent.force_map)
        self._gate = IntentGate(config.intent.gate)
        self._admittance = Admittance(config.intent.admittance, dt)
        # The torso linearisation, once: self-motion compensation, the MPC's torso model and the
        # supervisor's spring-law force all use it.
        a_c, b_accel, b_force = plant_model.linearize()
        if corrector is None:
            corrector = make_corrector(config, self.reference, self.drive, (a_c, b_accel))
        self.corrector: Corrector = faults.install_corrector_fault(corrector, config)
        self._self_motion = (
            SelfMotionModel(a_c, b_accel, dt) if est.self_motion_compensation else None
        )
        self.corrector.reset(self.reference.start_pose)
        self._supervisor = SafetySupervisor(config.safety, self.drive, dt)
        self._stuck = StuckImuDetector(config.safety.detectors, config.imu.rate_hz)
        # the paper estimator's per-sample path in C, the samples buffered until read (issue 13)
        self._samples = make_sample_path(
            config.control.compiled, self._estimator, self._supervisor, self._stuck
        )
        self._spring_gain = _spring_gain(a_c, b_force)
        follow = self._follow = config.intent.following
        # the angles -> human velocity in C (issue 13); partner following: the Python code
        self._front: TickFront | None = None
        if not follow.enabled:
            self._front = built(
                config.control.compiled,
                lambda: TickFront(
                    self._threshold_list,
                    self._deadband_mode,
                    self._force_map,
                    self._spring_gain,
                    self._gate,
                    self._admittance,
                    self._self_motion is not None,
                    dt,
                    self._self_motion,
                ),
                "the tick front",
            )
        # the planar deceleration every direction is sure of (braking reserve, start-up guard)
        sure_decel = (
            sure_deceleration_mps2(self.drive.jacobian_body, self.drive.wheel_accel_limit_radps2)
            if follow.enabled
            else math.inf
        )
        self._passivity = (
            PassivityController(
                follow.reserve_j,
                split=follow.passivity_ports == "split" or follow.passivity_flow == "measured",
                force_uncertainty_n=follow.force_uncertainty_n,
                storage_max_j=(math.inf if follow.storage_max_j is None else follow.storage_max_j),
                # the braking reserve: the deceleration every direction is sure of
                brake_decel_mps2=sure_decel if follow.brake_reserve else math.inf,
                brake_lag_s=config.drive.motor_time_constant_s + dt,
                brake_force_max_n=(
                    math.inf if follow.brake_force_max_n is None else follow.brake_force_max_n
                ),
                credit_sure=follow.observer_credit == "sure",
                torque_uncertainty_nm=follow.torque_uncertainty_nm,
            )
            if follow.enabled
            else None
        )
        kalman = follow.enabled and follow.impedance_estimator == "kalman"
        self._brake_stiffness = BrakingStiffness(
            follow.brake_stiffness_min_n_per_m,
            follow.brake_stiffness_sigmas if kalman else 0.0,
            follow.brake_stiffness_memory_s,
            dt,
            # the estimator's prior standard deviation (its prior stiffness); not an instance,
            # whose filter imports filterpy (and scipy.stats: ~0.6 s) in every process
            std_max_n_per_m=ImpedanceEstimator.PRIOR_STIFFNESS_N_PER_M,
        )
        # the damping the braking reserve assumes: the estimate with the stiffness's margins
        self._brake_damping = (
            BrakingStiffness(
                0.0,
                follow.brake_stiffness_sigmas,
                follow.brake_stiffness_memory_s,
                dt,
                std_max_n_per_m=ImpedanceEstimator.PRIOR_DAMPING_NS_PER_M,
            )
            if kalman and follow.brake_reserve and follow.brake_damping
            else None
        )
        self._force_error = (
            ForceErrorBound(
                follow.impedance_delay_s,
                dt,
                follow.force_error_window_s,
                follow.force_error_gain,
                follow.force_uncertainty_n,
            )
            if self._passivity is not None and kalman and follow.force_error_bound == "residual"
            else None
        )
        self._stiffness = (
            StiffnessEstimator(follow.stiffness_time_constant_s)
            if follow.enabled and follow.damping_per_stiffness_s > 0.0 and not kalman
            else None
        )
        self._impedance = (
            ImpedanceEstimator(
                forgetting_time_s=follow.impedance_forgetting_s, delay_s=follow.impedance_delay_s
            )
            if kalman
            else None
        )
        # the MPC's interaction-force objective reads the partner's hand from the estimate
        set_partner = getattr(self.corrector, "set_partner", None)
        self._set_partner = (
            set_partner
            if kalman and set_partner is not None and getattr(
                getattr(self.corrector, "config", None), "w_force", 0.0
            ) > 0.0
            else None
        )  # fmt: skip
        # the corrector is told what the base really got (following only)
        applied = getattr(self.corrector, "applied", None)
        self._applied = applied if follow.enabled else None
        self._damping0 = config.intent.admittance.damping_ns_per_m
        # the supervisor's quasi-static stop force (the same spring-law force it judges)
        qs_limit = config.safety.quasi_static_fraction * config.safety.quasi_static_force_n
        self._yield_limit_n = (
            qs_limit
            if follow.enabled and follow.yield_speed_mps > 0.0 and follow.yield_onset_n < qs_limit
            else None
        )
        self._phase: PhaseFollower | PartnerPhase | FigurePhase | None = None
        if follow.enabled and follow.phase_force == "figure":
            self._phase = FigurePhase(
                self.reference.pose,
                self.reference.velocity,
                self.reference.duration_s,
                config.dt_s,
                follow.impedance_delay_s,
                follow.phase_rate_max,
                follow.phase_lead_max_s,
                follow.phase_window_s,
            )
        elif follow.enabled and follow.phase_force == "motion":
            self._phase = PartnerPhase(
                self.reference.velocity,
                self.reference.duration_s,
                config.dt_s,
                follow.phase_rate_max,
                follow.phase_lead_max_s,
                follow.phase_window_s,
            )
        elif follow.enabled:
            self._phase = PhaseFollower(
                follow.phase_rate_max, follow.phase_lead_force_n, follow.phase_lead_max_s
            )
        self._phase_preview_s = (
            follow.phase_preview_s if isinstance(self._phase, PartnerPhase | FigurePhase) else 0.0
        )
        self._startup = (
            StartupGuard(
                follow.startup_stiffness_n_per_m,
                follow.startup_energy_j,
                follow.startup_release_force_n,
                sure_decel,  # as the braking reserve's
                config.drive.motor_time_constant_s + dt,
                follow.impedance_delay_s,
                dt,
                follow.startup_damping_ns_per_m,
            )
            if follow.enabled and follow.startup_stiffness_n_per_m is not None
            else None
        )
        self._prev_cmd = np.zeros(3)
        self._angles = np.zeros(3)
        self._theta_last = float(self.reference.start_pose[2])
        self._prev_wheel_cmd = np.zeros(self.drive.n_wheels)
        self._prev_wheels = [0.0] * self.drive.n_wheels
        """:attr:`_prev_wheel_cmd` as floats (the compiled tick's, :meth:`_tick_front`)."""
        self._w_max = self.drive.wheel_speed_limit_radps
        self._jacobian_body = self.drive.jacobian_body
        self._a_max = self.drive.wheel_accel_limit_radps2
        self.n_ticks = 0
        """Ticks run so far."""

    # ----------------------------------------------------------------------------- inputs
    @property
    def estimator(self) -> Any:
        """The attitude estimator (the IMU samples observed so far run through it first)."""
        if self._samples is not None:
            self._samples.flush()
            self._samples.sync()  # its whole state in its objects
        return self._estimator

    @property
    def supervisor(self) -> SafetySupervisor:
        """The safety supervisor (the IMU samples observed so far counted in it first)."""
        if self._samples is not None:
            self._samples.flush()
        return self._supervisor

    @property
    def calibrated(self) -> bool:
        """True once :meth:`calibrate` has seen enough still samples."""
        return self._calibration.done

    def calibrate(self, samples: Iterable[ImuSample]) -> bool:
        """Feed still, untouched IMU samples; return :attr:`calibrated`.

        Call with batches (e.g. every sample of one control period) until it returns True. All
        samples of the batch are used, also those after calibration completed within it.

        Raises
        ------
        DanceMpcError
            If called again after calibration completed.
        """
        if self._calibration.done:
            raise DanceMpcError("the controller is calibrated already; observe() the samples")
        gyro_zero, estimator, calibration = self._gyro_zero, self._estimator, self._calibration
        for sample in samples:
            if not gyro_zero.done:
                gyro_zero.add(sample)
                if gyro_zero.done and self._samples is not None:
                    self._samples.set_gyro_offset(gyro_zero.offset_values)
                continue
            self._angles = estimator.update(gyro_zero.apply(sample))
            calibration.add(self._angles)
        return calibration.done

    def _hand_sure(self, base: BaseState) -> bool:
        """Whether the MPC may be told the partner's estimated hand.

        Only while the force-error bound of the last tick is at most ``hand_error_fraction_max``
        of the force now (always without the bound or the fraction).
        """
        fraction = self._follow.hand_error_fraction_max
        if fraction is None or self._force_error is None or self._impedance is None:
            return True
        force = self._impedance.force_now(base.pose, base.velocity)
        size = float(np.hypot(*force)) if force is not None else 0.0
        bound = self._force_error.bound_n
        return bool(bound <= max(fraction * size, self._follow.force_uncertainty_n))

    def observe(self, sample: ImuSample) -> None:
        """One IMU sample after calibration: gyro offset removed, estimator, safety health."""
        paper = self._paper_estimator
        if paper is None:
            self._angles = self._estimator.update(self._gyro_zero.apply(sample))
            self._supervisor.observe_sample(self._estimator.last_flags)
            self._stuck.observe(sample)
            return
        samples = self._samples
        if samples is not None:
            # buffered as floats, run at the next read (the tick); else the Python path
            if samples.add_sample(sample):
                return
            samples.flush()  # then this one through the Python code, on the objects' state
            samples.sync()
        # The paper's estimator on the sample's floats: the offset subtracted axis by axis (what
        # the array subtraction of _GyroZero.apply does), no sample or array made per sample.
        gx, gy, gz = three_floats(sample.gyro_radps)
        ax, ay, az = three_floats(sample.acc_mps2)
        ox, oy, oz = self._gyro_zero.offset_values
        flags = paper.update_values(
            sample.t_s, gx - ox, gy - oy, gz - oz, ax, ay, az,
            sample.base_yaw_rate_radps, sample.base_accel_body_mps2,
        )  # fmt: skip
        self._supervisor.observe_sample(flags)
        self._stuck.observe_values(ax, ay, az, gx, gy, gz)

    # ------------------------------------------------------------------------------- tick
    def tick(self, t_s: float, base: BaseState) -> Command:
        """One control tick at music time ``t_s`` [s] with the base's odometry ``base``.

        Raises
        ------
        DanceMpcError
            If the controller is not calibrated.
        """
        if not self._calibration.done:
            raise DanceMpcError("tick() before calibrate() completed")
        if self._front is not None:  # partner following off, compiled: the same tick, leaner
            return self._tick_front(t_s, base)
        if self._samples is not None:  # this tick's IMU samples, observed so far
            self._samples.flush()
        t, dt, drive = t_s, self.dt_s, self.drive
        theta = float(base.pose[2])
        if not math.isfinite(theta):  # bad odometry: rotate with the last good heading
            theta = self._theta_last
        self._theta_last = theta
        rot = rotation_world_to_body(theta)  # world -> body at this tick's heading, once
        to_world = rot.T
        jacobian = drive.jacobian_body @ rot  # drive.jacobian_world(theta)
        # A frozen IMU while the base moves (issue 15): judged on the samples since the last tick
        # against the velocity they produced and the command that produced it.
        stuck_signs = self._stuck.tick(base.velocity, self._prev_cmd) if self.n_ticks else []
        if self._self_motion is not None and self.n_ticks:
            # the base acceleration over the last period (measured after it); unknown: held
            accel = np.asarray(base.accel, dtype=float)
            if all_finite(accel):
                self._self_motion.step(rot @ accel)
        if self._paper_estimator is not None:  # observe() leaves the estimate in the estimator
            self._angles = self._paper_estimator.angles_rad
        front = self._front
        if front is not None:  # partner following off: the front in one C call
            follow, phase, t_ref = self._follow, None, t
            spring_world = observed_world = _NO_FORCE
            k_hat, k_std, d_hat, d_std, force_now = None, 0.0, 0.0, 0.0, None
            pose_desired, v_ref = self.reference.pose_velocity(t)
            vx_ref, vy_ref, _ = v_ref.tolist()
            tilt = self._self_motion.tilt_rad if self._self_motion is not None else None
            front.use_baseline(self._calibration._baseline)
            (
                relative, force_est, force_spring, accepted, active, qh_body, qh_world, _speed
            ) = front.step(self._angles, tilt, vx_ref, vy_ref, theta)  # fmt: skip
        else:
            relative = self._calibration.relative(self._angles)
            if self._self_motion is not None:
                relative = relative - self._self_motion.tilt_rad
            relative_raw = relative
            relative = deadband_vector(relative, self._threshold_list, self._deadband_mode)
            force_est = self._force_map.force_body(relative)
            # The supervisor needs the physical force, which eq. (12) saturates by design (at
            # force_max_n, far below the ISO limits): the spring law of the linearised torso.
            force_spring = self._spring_gain @ relative
            follow = self._follow
            # the passivity observer's and the impedance estimate's force (observer_force)
            force_observed = (
                self._spring_gain @ relative_raw
                if follow.enabled and follow.observer_force == "raw"
                else force_spring
            )
            # both in the world frame, once a tick: only the following design reads them
            spring_world = observed_world = _NO_FORCE
            if follow.enabled:
                spring_world = to_world @ force_spring
                observed_world = (
                    spring_world if force_observed is force_spring else to_world @ force_observed
                )
            phase = self._phase
            if phase is None:  # the music's time: the record's pose from the same interval search
                t_ref = t
                pose_desired, v_ref = self.reference.pose_velocity(t)
            else:
                t_ref = phase.phase_s + self._phase_preview_s
                v_ref = self.reference.velocity(t_ref)
                pose_desired = self.reference.pose(t)
            vx_ref, vy_ref, _ = v_ref.tolist()
            desired_speed = float(np.hypot(vx_ref, vy_ref))
            accepted, active = self._gate.update(force_est, desired_speed, dt)
            k_hat = None
            k_std = 0.0
            d_hat, d_std = 0.0, 0.0
            if self._stiffness is not None:
                k_hat = self._stiffness.step(spring_world, base.velocity, dt)
            elif self._impedance is not None:
                impedance = self._impedance.step(observed_world, base.pose, base.velocity, dt)
                k_hat = impedance.stiffness_n_per_m
                k_std = impedance.stiffness_std_n_per_m
                d_hat, d_std = impedance.damping_ns_per_m, impedance.damping_std_ns_per_m
                figure = (
                    phase.hand(t, follow.hand_window_min_s)
                    if follow.hand_source == "figure" and isinstance(phase, FigurePhase)
                    else None
                )
                if self._set_partner is not None and figure is not None:
                    # the partner's own figure at their lead, scale and offset (the fit's K)
                    fit = phase.last_fit if isinstance(phase, FigurePhase) else None
                    k_fit = fit.stiffness_n_per_m if fit is not None else 0.0
                    self._set_partner(figure[0] - base.pose[:2], figure[1], k_fit)
                elif self._set_partner is not None:
                    hand = self._impedance.partner_hand(base.pose, base.velocity)
                    if hand is not None and bool(active[:2].any()) and self._hand_sure(base):
                        self._set_partner(*hand, k_hat)
                    else:
                        self._set_partner(None)
            if k_hat is not None and follow.damping_per_stiffness_s > 0.0:
                self._admittance.set_planar_damping(
                    min(
                        max(self._damping0, follow.damping_per_stiffness_s * k_hat),
                        follow.damping_max_ns_per_m,
                    )
                )
            # the planar force now, the impedance estimate's sensor lag compensated (world frame)
            force_now = (
                self._impedance.force_now(base.pose, base.velocity)
                if self._impedance is not None
                and (
                    follow.phase_force in ("predicted", "motion")
                    or "predicted" in (follow.admittance_force, follow.observer_force)
                )
                else None
            )
            if follow.enabled and follow.admittance_force == "predicted" and force_now is not None:
                f_in = np.array([*(rot[:2, :2] @ force_now), force_spring[2]])  # twist: spring law
                qh_body = self._admittance.step(np.where(active, f_in, 0.0))
            elif follow.enabled and follow.admittance_force in ("spring", "predicted"):
                qh_body = self._admittance.step(np.where(active, force_spring, 0.0))
            else:
                qh_body = self._admittance.step(accepted)
            qh_world = to_world @ qh_body
            if follow.enabled and follow.admittance_about == "reference":
                # the force explains the deviation from the music's velocity, not the whole motion
                qh_world = qh_world + v_ref
                qh_body = rot @ qh_world
        out = self.corrector.step(
            CorrectorInput(
                t_s=t_ref,
                pose=base.pose,
                velocity=base.velocity,
                q_human=qh_world,
                human_active=active,
                force_body=accepted,
                torso_rad=relative,
            )
        )
        cmd_corrector = out.cmd
        if self._passivity is not None:
            f_port = observed_world
            if follow.observer_force == "predicted" and force_now is not None:
                f_port = np.array([force_now[0], force_now[1], f_port[2]])
            if self._force_error is not None:
                # the realised error of the force now bounds the controller's force
                d_f = self._force_error.step(observed_world[:2], force_now)
                self._passivity.set_force_error(d_f)
            if follow.passivity_flow == "measured":
                # the flow of the last period as measured, then the next command bounded
                self._passivity.observe(f_port, base.velocity, dt)
                fit = phase.last_fit if isinstance(phase, FigurePhase) else None
                if fit is not None and follow.brake_impedance == "figure":
                    k_hat, k_std = fit.stiffness_n_per_m, fit.stiffness_std_n_per_m
                    d_hat, d_std = fit.damping_ns_per_m, fit.damping_std_ns_per_m
                k_brake = self._brake_stiffness.step(k_hat if k_hat is not None else 0.0, k_std)
                d_brake = (
                    self._brake_damping.step(d_hat, d_std)
                    if self._brake_damping is not None
                    else 0.0
                )
                cmd_corrector = self._passivity.limit(
                    f_port, out.cmd, dt, k_brake, d_brake
                ).cmd_world
            else:
                cmd_corrector = self._passivity.step(f_port, out.cmd, dt).cmd_world
        if self._startup is not None:
            cmd_corrector = self._startup.step(
                base.pose[:2], base.velocity[:2], cmd_corrector, spring_world[:2]
            )
        if self._yield_limit_n is not None:
            cmd_corrector = yield_to_force(
                spring_world,
                cmd_corrector,
                follow.yield_onset_n,
                self._yield_limit_n,
                follow.yield_speed_mps,
            )
        if isinstance(phase, FigurePhase):
            # the partner's lead from the measured force on the known figure
            phase.step(t, observed_world, base.pose, base.velocity)
        elif isinstance(phase, PartnerPhase):
            # the partner's hand: where their spring would rest, p + F_now / K (world frame)
            hand_now = None
            if force_now is not None and self._impedance is not None:
                k = max(self._impedance.estimate.stiffness_n_per_m, HAND_STIFFNESS_MIN_N_PER_M)
                hand_now = base.pose[:2] + force_now / k
            phase.step(t, hand_now)
        elif phase is not None:
            if follow.phase_force == "predicted" and force_now is not None:
                # the partner's timing from the force now, held while it is small (following
                # well), never returned to the music by a release of the intent gate
                phase.step(t, force_now, v_ref, dt, True)
            else:
                phase.step(t, to_world @ accepted, v_ref, dt, bool(active[:2].any()))
        estimator = self._estimator
        safety = self._supervisor.step(
            SafetyInput(
                t_s=t,
                theta_rad=theta,
                cmd_world=cmd_corrector,
                status=out.status,
                fallback=out.fallback,
                force_body=force_spring,
                estimator_healthy=estimator.healthy,
                bias_radps=estimator.bias_radps,
                torso_rad=relative,
                fault_signs=tuple(stuck_signs),
                rot_world_to_body=rot,  # this tick's, at theta (finite)
                jacobian_world=jacobian,
            )
        )
        cmd = safety.cmd_world
        wheel_speeds = safety.wheel_cmd_radps
        if follow.enabled and safety.state.startswith("stop"):
            cmd = compliant_stop(
                spring_world,
                self._prev_cmd,
                dt,
                follow.stop_yield_force_n,
                follow.stop_yield_damping_ns_per_m,
                follow.stop_yield_speed_mps,
                follow.stop_yield_accel_mps2,
            )
            cmd = wheel_guard(
                cmd,
                self._prev_wheel_cmd,
                jacobian,
                drive.wheel_speed_limit_radps,
                drive.wheel_accel_limit_radps2,
                dt,
            )
            wheel_speeds = jacobian @ cmd
            self._supervisor.applied(wheel_speeds)
        self._prev_cmd = cmd
        if self._applied is not None:
            self._applied(cmd)
        wheel_cmd = jacobian @ cmd
        # What the corrector asked the wheels for, before the supervisor bounded it.
        cmd_out = out.cmd
        demand = jacobian @ (
            cmd_out if all_finite(cmd_out) else np.where(np.isfinite(cmd_out), cmd_out, 0.0)
        )
        ratios = self._wheel_ratios(
            wheel_cmd.tolist(), demand.tolist(), self._prev_wheel_cmd.tolist()
        )
        self._prev_wheel_cmd = wheel_cmd
        record = TickRecord(
            t_s=t,
            pose=_float_copy(base.pose),
            velocity=_float_copy(base.velocity),
            pose_desired=pose_desired,
            pose_ref=_float_copy(out.pose_ref),
            cmd=cmd,
            angles=_float_copy(self._angles),
            relative=relative,
            force_est=force_est,
            force_spring=force_spring,
            force_accepted=_float_copy(accepted),
            q_human_body=qh_body,
            active=active.astype(float),
            wheel_speed_ratio_max=ratios[0],
            wheel_accel_ratio_max=ratios[1],
            demand_speed_ratio_max=ratios[2],
            demand_accel_ratio_max=ratios[3],
            solve_time_s=out.solve_time_s,
            solver_status=out.status,
            iterations=out.iterations,
            fallback=out.fallback,
            safety_state=safety.state,
        )
        self.n_ticks += 1
        return Command(
            t_s=t,
            velocity_world=cmd,
            wheel_speeds_radps=wheel_speeds,
            theta_rad=theta,
            mode=safety.mode,
            record=record,
        )

    def _wheel_ratios(
        self, wheels: list[float], demands: list[float], prev: list[float]
    ) -> tuple[float, float, float, float]:
        """The record's wheel speed, wheel acceleration, demand speed and demand accel ratios.

        On floats: the peaks of the command's and the demand's wheel speeds [1/s] and of their
        changes from ``prev`` over a tick, over the drive's limits.
        """
        dt = self.dt_s
        return (
            peak_abs_list(wheels) / self._w_max,
            peak_abs_list([(w - p) / dt for w, p in zip(wheels, prev, strict=True)]) / self._a_max,
            peak_abs_list(demands) / self._w_max,
            peak_abs_list([(w - p) / dt for w, p in zip(demands, prev, strict=True)]) / self._a_max,
        )

    def _tick_front(self, t: float, base: BaseState) -> Command:
        """:meth:`tick` with the tick front in C (partner following off, ``control.compiled``).

        The reference code's operations in its order on the same state, without what following
        off does not need: the front's outputs are used as they come (fresh arrays), the
        supervisor judges the tick's values (:meth:`SafetySupervisor.step_values`) and the
        wheel ratios are one loop on floats (tests/test_tick_fastpaths.py pins the two).
        """
        if self._samples is not None:  # this tick's IMU samples, observed so far
            self._samples.flush()
        front = self._front
        assert front is not None
        theta = float(base.pose[2])
        if not math.isfinite(theta):  # bad odometry: rotate with the last good heading
            theta = self._theta_last
        self._theta_last = theta
        rot = rotation_world_to_body(theta)  # world -> body at this tick's heading, once
        jacobian = self._jacobian_body @ rot  # (NumPy's: the supervisor's rules compare exactly)
        n_ticks = self.n_ticks
        stuck_signs = self._stuck.tick(base.velocity, self._prev_cmd) if n_ticks else []
        accel = None  # the base's world-frame acceleration the front's self-motion model takes
        if self._self_motion is not None and n_ticks:
            a = base.accel
            ax, ay, az = a.tolist() if _vec3(a) else np.asarray(a, dtype=float).reshape(3).tolist()
            if math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az):
                accel = (ax, ay, az)
        if self._paper_estimator is not None:  # observe() leaves the estimate in the estimator
            self._angles = self._paper_estimator.angles_rad
        pose_desired, v_ref = self.reference.pose_velocity(t)
        vx_ref, vy_ref, _ = v_ref.tolist()
        front.use_baseline(self._calibration._baseline)
        (
            relative, force_est, force_spring, accepted, active, active_f, qh_body, qh_world
        ) = front.step_views(self._angles, None, vx_ref, vy_ref, theta, accel)  # fmt: skip
        out = self.corrector.step(
            CorrectorInput(t, base.pose, base.velocity, qh_world, active, accepted, relative)
        )
        estimator = self._estimator
        cmd, wheel_speeds, mode, state = self._supervisor.step_values(
            t, theta, out.cmd, out.status, out.fallback, force_spring, estimator.healthy,
            estimator.bias_radps, relative, tuple(stuck_signs), rot, jacobian,
        )  # fmt: skip
        self._prev_cmd = cmd
        # the wheel speeds of the command and of the corrector's demand (a non-finite entry as
        # 0), their peaks and their changes' peaks [1/s] on floats, in one loop
        vx, vy, om = cmd.tolist()
        dx, dy, dz = three_floats(out.cmd)
        isfinite = math.isfinite
        dx, dy, dz = (
            (dx if isfinite(dx) else 0.0),
            (dy if isfinite(dy) else 0.0),
            (dz if isfinite(dz) else 0.0),
        )
        rows = jacobian.tolist()
        wheels = [jx * vx + jy * vy + jz * om for jx, jy, jz in rows]
        demands = [jx * dx + jy * dy + jz * dz for jx, jy, jz in rows]
        ratios = self._wheel_ratios(wheels, demands, self._prev_wheels)
        self._prev_wheels = wheels
        record = TickRecord(
            t,
            _float_copy(base.pose),
            _float_copy(base.velocity),
            pose_desired,
            _float_copy(out.pose_ref),
            cmd,
            _float_copy(self._angles),
            relative,
            force_est,
            force_spring,
            accepted,
            qh_body,
            active_f,
            *ratios,
            out.solve_time_s,
            out.status,
            out.iterations,
            out.fallback,
            state,
        )
        self.n_ticks = n_ticks + 1
        return Command(t, cmd, wheel_speeds, theta, mode, record)

    @property
    def events(self) -> list[SafetyEvent]:
        """The supervisor's intervention episodes so far."""
        return list(self.supervisor.events)
