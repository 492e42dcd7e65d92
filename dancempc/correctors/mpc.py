"""The MPC corrector: a receding-horizon tracker of the music-timed path under the wheels' limits.

It replaces the paper's cumulative waypoint offset (eq. 15) by a QP solved every control tick
(formulation in :mod:`dancempc.correctors.qp`, solvers in :mod:`dancempc.correctors.backends`).

Human input and the accepted offset
-----------------------------------
On the axes (x, y, twist) where state judgement accepts the person's force, the velocity target is
eq. (8), ``(1 - k1) v_desire + k1 v_human``, and the *accepted offset* integrates the blended minus
the desired velocity, ``k1 (v_human - v_desire)``. On a released axis the offset decays as
``exp(-t / recovery_time_constant_s)`` (0 keeps it for ever, like the paper), and the velocity
target is the derivative of the shifted reference, ``v_desire - offset / tau``, so that the
velocity and the position terms of the cost agree. ``pose_ref`` is the reference pose plus the
offset; untouched, it is the reference pose exactly. Over the horizon the human velocity is held
at its current value (a zero-order hold: the admittance's own time constant, M/D ~ 0.13 s, is
short against the horizon, and holding is the prediction that never invents a push); the offset
is predicted with the same rules.

Command and limits
------------------
The command of a tick is the world-frame velocity ``v_1 = v_0 + dt u_0``. ``v_0`` is the previous
command (``velocity_state: command``, the base being velocity controlled) or the measured
velocity. The wheel-speed and wheel-acceleration constraints of stage 0 are exact (current
heading, previous commanded wheel speeds), so an exact solution's command is within the limits.
Every command then passes a guard in wheel space: the speed is scaled to its limit and the change
of wheel speeds to the acceleration limit (acceleration first: it is what the motors can do).

Fallback
--------
A tick whose solve is not ``solved`` (or ``solved_inaccurate`` with a finite result that passes
the stage-0 feasibility check), or is over ``solver.time_budget_s``, uses the previous plan
shifted by the ticks since it was made, for at most ``max_fallback_s`` (whole ticks); after that
the commanded wheel speeds are scaled down at the maximum deceleration to a stop. A command is
never non-finite. ``fallback_counts`` counts the ticks of each kind. The solve time is read on the
corrector's ``clock`` (default: the clock ``solver.budget_clock`` names, the solving thread's CPU
time, so a simulation on a busy machine is not late where a quiet one is not; ``wall`` for real
time); tests pass a :class:`~dancempc.clock.StepClock` so "late" never depends on the machine.

``reset`` solves the problem of music time 0 once, untimed, so the first tick starts warm.

Torso (optional): with ``torso_model`` and the linearised torso dynamics passed as ``torso``, the
QP penalises (``w_tilt``) the torso tilt its own planned accelerations excite, starting from the
corrector's running prediction of that self-motion tilt.

Fault injection (for the safety layer's tests): ``fault_injector(tick, solution)`` may return a
replacement :class:`~dancempc.correctors.backends.QpSolution`; :func:`force_failure` builds one
that fails given ticks.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np

from dancempc import clock as clocks
from dancempc.config import MpcConfig, SolverConfig, whole_ticks
from dancempc.correctors.backends import QpSolution, make_backend
from dancempc.correctors.base import CorrectorInput, CorrectorOutput
from dancempc.correctors.qp import NX, MpcQp, QpParams
from dancempc.correctors.registry import backend_spec
from dancempc.correctors.status import SolverStatus
from dancempc.correctors.tickmap import StepTail, TickMap
from dancempc.correctors.window import CompiledWindow
from dancempc.discretize import zoh
from dancempc.errors import DanceMpcWarning
from dancempc.floats import all_finite, all_finite_list
from dancempc.reference import Reference
from dancempc.robot.drive import Drive, rotation_world_to_body

if TYPE_CHECKING:
    from dancempc.correctors.backends.daqp_native import NativeStep

__all__ = [
    "FaultInjector",
    "MpcCorrector",
    "MpcPlan",
    "MpcStepResult",
    "force_failure",
    "nan_solution",
    "resolve_heading",
]

logger = logging.getLogger(__name__)

FaultInjector = Callable[[int, QpSolution], "QpSolution | None"]
"""``(tick, solution) -> replacement or None``; ticks count from 0 after ``reset``."""

_NO_FLOOR = np.zeros(4)
_NO_FLOOR.flags.writeable = False

_FEASIBILITY_TOL = 1e-3
"""Relative stage-0 violation up to which a ``solved_inaccurate`` result is still used."""


def nan_solution(solution: QpSolution, **changes: Any) -> QpSolution:
    """``solution`` with a NaN result and any other fields changed (for fault injection)."""
    return replace(
        solution,
        z=np.full_like(solution.z, np.nan),
        inputs=np.full_like(solution.inputs, np.nan),
        **changes,
    )


def force_failure(
    ticks: Iterable[int], status: SolverStatus | str = SolverStatus.FORCED_FAILURE
) -> FaultInjector:
    """A fault injector that makes the solve of the given ticks fail with ``status``.

    Raises
    ------
    ValueError
        If ``status`` is not a :class:`SolverStatus` value.
    """
    bad = frozenset(int(t) for t in ticks)
    status = SolverStatus(status)

    def inject(tick: int, solution: QpSolution) -> QpSolution | None:
        if tick not in bad:
            return None
        return nan_solution(solution, found=False, status=status)

    return inject


def resolve_heading(config: MpcConfig, solver: SolverConfig) -> str:
    """The heading linearisation actually used.

    ``auto`` is ``frozen`` for the backends with constant matrices (no refactorisation per tick:
    daqp, osqp), ``plan`` for the others (casadi-*); see :mod:`dancempc.correctors.registry`.
    """
    mode = config.heading_linearisation
    if mode == "auto":
        return "frozen" if backend_spec(solver.backend).constant_matrices else "plan"
    return mode


class MpcPlan:
    """The predicted trajectory of one solve, world frame (worked out when first read).

    Attributes
    ----------
    t_s
        Music time of the tick that made it [s].
    states
        (N + 1, 6) x [m], y [m], theta [rad], vx [m/s], vy [m/s], omega [rad/s].
    inputs
        (N, 3) accelerations [m/s^2, rad/s^2].
    pose_ref
        (N, 3) shifted reference of stages 1..N.
    """

    def __init__(
        self,
        t_s: float,
        qp: MpcQp,
        pose: np.ndarray,
        x0: np.ndarray,
        inputs_h: np.ndarray,
        pose_ref_h: np.ndarray,
        theta_rad: float,
    ) -> None:
        # the solve's own numbers (heading frame, at heading theta_rad); the world frame is made
        # on demand, since most ticks never read it (the fallback and the ``plan`` heading do)
        self.t_s = t_s
        self._qp = qp
        self._pose = pose
        self._x0 = x0
        self._inputs_h = inputs_h
        self._pose_ref_h = pose_ref_h
        self._theta = theta_rad

    @cached_property
    def _rot(self) -> np.ndarray:
        """World -> heading frame at the solve's heading."""
        return rotation_world_to_body(self._theta)

    @cached_property
    def states(self) -> np.ndarray:
        """(N + 1, 6) predicted states, world frame."""
        pose, rot = self._pose, self._rot
        states_h = self._qp.rollout(self._x0, self._inputs_h)
        states = np.empty_like(states_h)
        states[:, :2] = pose[:2] + states_h[:, :2] @ rot[:2, :2]
        states[:, 2] = pose[2] + states_h[:, 2]
        states[:, 3:6] = states_h[:, 3:6] @ rot
        return states

    @cached_property
    def inputs(self) -> np.ndarray:
        """(N, 3) planned accelerations, world frame."""
        return self._inputs_h @ self._rot

    @cached_property
    def pose_ref(self) -> np.ndarray:
        """(N, 3) shifted reference of stages 1..N, world frame."""
        pose, rot = self._pose, self._rot
        pose_ref = np.empty_like(self._pose_ref_h)
        pose_ref[:, :2] = pose[:2] + self._pose_ref_h[:, :2] @ rot[:2, :2]
        pose_ref[:, 2] = pose[2] + self._pose_ref_h[:, 2]
        return pose_ref

    @property
    def commands(self) -> np.ndarray:
        """(N, 3) velocity commands of stages 0..N-1 (the states' velocities 1..N)."""
        return self.states[1:, 3:6]


class _TickParams:
    """What a step reads of the parameters (``x0``, ``pose_ref``), as views of a full vector."""

    __slots__ = ("pose_ref", "x0")

    def __init__(self, full: np.ndarray, horizon: int) -> None:
        self.x0 = full[:NX]
        self.pose_ref = full[NX : NX + 3 * horizon].reshape(horizon, 3)


@dataclass(frozen=True)
class MpcStepResult:
    """What one tick decided (STYLE habit 2).

    Attributes
    ----------
    found
        The solve was used.
    u
        Applied acceleration this tick, world frame [m/s^2, rad/s^2].
    cmd
        Velocity command, world frame.
    plan
        The plan in use (None before the first good solve); ``x_pred`` its states.
    status, solve_time_s, iterations, fallback
        Solver bookkeeping; fallback is "", "shifted_plan" or "brake".
    clipped
        The wheel-space guard changed the command.
    wheel_speed_ratio_max
        Largest |commanded wheel speed| / limit.
    wheel_accel_ratio_max
        Largest |commanded wheel speed change| / (limit dt).
    """

    found: bool
    u: np.ndarray
    cmd: np.ndarray
    plan: MpcPlan | None
    status: SolverStatus
    solve_time_s: float
    iterations: int
    fallback: str
    clipped: bool
    wheel_speed_ratio_max: float
    wheel_accel_ratio_max: float
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def x_pred(self) -> np.ndarray | None:
        """(N + 1, 6) predicted states of the plan in use (None before the first good solve)."""
        return None if self.plan is None else self.plan.states


class MpcCorrector:
    """Receding-horizon corrector (implements :class:`~dancempc.correctors.base.Corrector`).

    Parameters
    ----------
    config
        MPC weights, horizon, limits, recovery.
    solver
        QP backend and its settings.
    reference
        Music-timed path: ``pose(t)``, ``velocity(t)`` (float or (N,) array of times [s]).
    drive
        Wheel kinematics and limits.
    dt_s
        Control period [s].
    fault_injector
        Optional ``(tick, solution) -> replacement | None`` (see :func:`force_failure`).
    torso
        Continuous linearised torso dynamics ``(a, b_accel)``: states (roll, pitch, twist and
        their rates), input the base's body-frame acceleration, e.g. from
        ``PinocchioPlant.linearize()``. Used when ``config.torso_model`` is true: the QP then
        penalises ``w_tilt`` times the tilt its own accelerations excite.
    clock
        Times each solve against ``solver.time_budget_s`` [s]; default
        :func:`dancempc.clock.default_clock` of ``solver.budget_clock`` (the solving thread's
        CPU time unless it says ``wall``).
    """

    _last_params: QpParams | None
    _last_full: np.ndarray | None

    def __init__(
        self,
        config: MpcConfig,
        solver: SolverConfig,
        reference: Any,
        drive: Drive,
        dt_s: float,
        fault_injector: FaultInjector | None = None,
        torso: tuple[np.ndarray, np.ndarray] | None = None,
        clock: clocks.Clock | None = None,
        offset_model: str = "mpc",
    ) -> None:
        if not dt_s > 0.0 or not math.isfinite(dt_s):
            raise ValueError(f"dt_s must be a positive finite period [s], got {dt_s!r}")
        if offset_model not in ("mpc", "paper"):
            raise ValueError(f"offset_model must be 'mpc' or 'paper', got {offset_model!r}")
        if offset_model == "paper":
            # Eq. (15): the offset is kept for ever and shifts the whole remaining path; the
            # interaction-force objective is the MPC's own (paper_feedback has none).
            config = config.model_copy(update={"recovery_time_constant_s": 0.0, "w_force": 0.0})
        self.offset_model = offset_model
        self.config = config
        self.solver_config = solver
        self.reference = reference
        self.drive = drive
        self.dt_s = float(dt_s)
        self.heading = resolve_heading(config, solver)
        self._torso_d: tuple[np.ndarray, np.ndarray] | None = None
        if config.torso_model and torso is not None:
            self._torso_d = zoh(np.asarray(torso[0], float), np.asarray(torso[1], float), self.dt_s)
        # The interaction-force objective w_f |p - p*|^2 (w_f = w_force K^2 <= w_max) and the
        # tracking (W - w_f) |p - r|^2, W = w_position + w_max, are one term
        # W |p - (r + (w_f / W) (p* - r))|^2 up to a constant: the QP keeps its constant Hessian,
        # only the blended reference moves.
        self._w_position_total = config.w_position + (
            config.w_force_position_max if config.w_force > 0.0 else 0.0
        )
        qp_config = (
            config.model_copy(update={"w_position": self._w_position_total})
            if config.w_force > 0.0
            else config
        )
        self.qp = MpcQp(
            qp_config,
            drive,
            dt_s,
            "plan" if self.heading != "frozen" else "frozen",
            torso=self._torso_d,
        )
        self.backend = make_backend(self.qp, solver)
        self.fault_injector = fault_injector
        self.clock = clock if clock is not None else clocks.default_clock(solver.budget_clock)
        if self._torso_d is None and (config.torso_model or config.w_tilt > 0.0):
            warnings.warn(
                "corrector.mpc.torso_model needs the torso linearisation (MpcCorrector(torso=...))"
                " and w_tilt needs torso_model: the MPC runs without torso tilt states",
                DanceMpcWarning,
                stacklevel=2,
            )
        self.reduced_speed = bool(config.use_reduced_speed)
        self._J = drive.jacobian_body
        self._J_pinv = np.linalg.pinv(self._J)
        self._w_max = float(drive.wheel_speed_limit_radps)
        self._a_step = float(drive.wheel_accel_limit_radps2) * self.dt_s  # [rad/s per tick]
        self._max_fallback_ticks = whole_ticks(config.max_fallback_s, self.dt_s)
        tau = config.recovery_time_constant_s
        self._offset_decay = math.exp(-self.dt_s / tau) if tau > 0.0 else 1.0
        N = config.horizon
        # music times of the tick (0) and of stages 1..N, relative to the tick's
        self._times = self.dt_s * np.arange(0, N + 1)
        self._stage_times = self._times[1:]
        tau = config.recovery_time_constant_s
        self._decay = np.exp(-self._stage_times / tau)[:, None] if tau > 0.0 else None
        self._plain_reference = type(reference) is Reference
        self._two_pi = 2.0 * math.pi
        self._theta_lin0 = np.zeros(N)
        self._theta_lin0.flags.writeable = False
        self._tick_map = self._make_tick_map(solver.tick_map)
        self._map_slices_of: TickMap | None = None
        self._map_slices: tuple[Any, ...] = ()
        self._window = self._make_window()
        self._tail = None
        if self._tick_map is not None:
            self._tail = StepTail(
                self._J,
                self._J_pinv,
                self._w_max,
                self._a_step,
                self.dt_s,
                self._torso_d,
                mode=self._tick_map.mode,
            )
        self._tail_done = False
        """The last solve was the native step's, which evaluated the tail on its solution."""
        self._native_step: NativeStep | None = None
        make_step = getattr(self.backend, "native_step", None)
        if solver.native_step and self._tail is not None and make_step is not None:
            assert self._tick_map is not None
            self._native_step = make_step(self._tick_map, self._tail)
        self.reset(np.zeros(3))

    def _make_tick_map(self, mode: str) -> TickMap | None:
        """The per-tick arithmetic as one CasADi call (``solver.tick_map``), or None.

        Backends with ``takes_evaluated`` (DAQP) take the QP data it writes, the others its
        parameter vectors (they update their own forms). ``auto`` compiles where a C compiler
        is found and falls back to NumPy otherwise (logged); ``compiled`` without a compiler
        raises.
        """
        if mode == "numpy":
            return None
        # DAQP takes the QP data themselves; the other backends take R and update their forms
        form = self.backend.form if getattr(self.backend, "takes_evaluated", False) else None  # type: ignore[attr-defined]
        tau = self.config.recovery_time_constant_s
        kwargs: dict[str, Any] = {
            "dt_s": self.dt_s,
            "decay": None if self._decay is None else self._decay[:, 0],
            "tau_s": tau,
            "offset_model": self.offset_model,
            "partner": self.config.w_force > 0.0,
        }
        if mode == "auto":
            try:
                return TickMap(self.qp, form, mode="compiled", **kwargs)
            except RuntimeError as error:
                logger.info("tick map not compiled (%s): NumPy arithmetic", error)
                return None
        return TickMap(self.qp, form, mode=mode, **kwargs)

    def _make_window(self) -> CompiledWindow | None:
        """The reference window as one C call writing into the compiled tick map's input.

        None without a compiled tick map, for another reference type or without a compiler
        (then :meth:`Reference.window`).
        """
        tm = self._tick_map
        if tm is None or tm.mode != "compiled" or not self._plain_reference:
            return None
        n = self.config.horizon + 1
        pose = tm.raw[tm.slices["ref_pose"]].reshape(n, 3)
        vel = tm.raw[tm.slices["ref_vel"]].reshape(n, 3)
        try:
            return CompiledWindow(self.reference, self._times, pose, vel)
        except RuntimeError as error:
            logger.info("reference window not compiled (%s): Reference.window", error)
            return None

    @property
    def last_params(self) -> QpParams | None:
        """The parameters of the last solve (decoded on demand when the tick map made them)."""
        if self._last_params is None and self._last_full is not None:
            self._last_params = self.qp.unpack_full(self._last_full)
        return self._last_params

    @last_params.setter
    def last_params(self, value: QpParams | None) -> None:
        self._last_params = value
        self._last_full = None

    # ------------------------------------------------------------------------------- state
    def reset(self, pose0: np.ndarray, velocity0: np.ndarray | None = None) -> None:
        """Start over at pose ``pose0`` (x, y, theta), at rest unless ``velocity0`` is given."""
        pose0 = np.asarray(pose0, dtype=float)
        self.tick = 0
        self.offset = np.zeros(3)
        self.cmd_prev = np.zeros(3) if velocity0 is None else np.asarray(velocity0, float).copy()
        self.wheel_prev = self._J @ rotation_world_to_body(float(pose0[2])) @ self.cmd_prev
        self.u_prev = np.zeros(3)
        self._theta_prev = float(pose0[2])
        self.torso_state = np.zeros(0 if self._torso_d is None else self._torso_d[0].shape[0])
        self.last_plan: MpcPlan | None = None
        self._last_result: MpcStepResult | None = None
        self._last_result_fields: tuple[Any, ...] | None = None
        self._last_params = None
        self._last_full = None
        self._partner: tuple[np.ndarray, np.ndarray, float] | None = None
        self._plan_age = 0
        self.consecutive_failures = 0
        self.fallback_counts = {"shifted_plan": 0, "brake": 0}
        self.n_solver_failures = 0
        self.backend.reset()
        self._warm_up(pose0)

    def _warm_up(self, pose0: np.ndarray) -> None:
        """Solve the problem of music time 0 once, untimed, so the first tick starts warm.

        A cold first solve (hundreds of OSQP iterations) would overrun the time budget and
        make the first tick a fallback; the result itself is discarded.
        """
        if not np.all(np.isfinite(pose0)):
            return
        t0 = 0.0
        ref_pose, ref_vel = self._reference(t0)
        inp = CorrectorInput(
            t_s=t0,
            pose=pose0,
            velocity=self.cmd_prev.copy(),
            q_human=np.zeros(3),
            human_active=np.zeros(3, dtype=bool),
        )
        rot = rotation_world_to_body(float(pose0[2]))
        self._solve(t0, pose0, inp, np.zeros(3), np.zeros(3), ref_pose, ref_vel, rot)
        self.last_params = None

    @property
    def n_fallbacks(self) -> int:
        """Ticks that did not use a fresh solve."""
        return sum(self.fallback_counts.values())

    @property
    def speed_limit_mps(self) -> float:
        """Body speed limit in force [m/s]."""
        cfg = self.config
        return cfg.reduced_speed_mps if self.reduced_speed else cfg.speed_limit_mps

    # ----------------------------------------------------------------------- human offset
    def _update_offset(
        self,
        kappa: np.ndarray,
        q_human: np.ndarray,
        v_des: np.ndarray,
        rot: np.ndarray,
        flags: list[float] | None = None,
    ) -> None:
        """Advance the accepted offset (world frame) by one tick.

        ``kappa`` flags body axes (x, y, twist), so the increment ``kappa (q_human - v_des)`` and
        the decay of the released axes are taken in the body frame at the current heading
        (``rot``: world to body) and the result is rotated back once. ``flags``: ``kappa`` as
        a list (the step has it).
        """
        if flags is None:
            flags = kappa.tolist()
        if not (flags[0] > 0.0 or flags[1] > 0.0 or flags[2] > 0.0):
            # every axis released: a uniform decay, the same in any frame
            self.offset = self.offset * self._offset_decay
            return
        active = kappa > 0.0
        offset_b = rot @ self.offset
        grown = offset_b + self.dt_s * kappa * (rot @ (q_human - v_des))
        self.offset = rot.T @ np.where(active, grown, offset_b * self._offset_decay)

    def _predict_offsets(
        self, kappa: np.ndarray, q_human: np.ndarray, v_prev: np.ndarray, rot: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | float]:
        """(N, 3) offsets at stages 1..N and the recovery velocity they add on released axes.

        ``v_prev`` is the desired velocity of stages 0..N-1 (world frame). The result is in the
        heading frame (the body frame of this tick, ``rot``: world to body), the frame of the
        flags ``kappa`` and of the QP: the flags and the human velocity are held over the horizon.
        """
        if self.offset_model == "paper":
            # Eq. (15) has no preview: every later waypoint is shifted by today's offset.
            return np.broadcast_to(rot @ self.offset, v_prev.shape).copy(), 0.0
        dt, tau = self.dt_s, self.config.recovery_time_constant_s
        active = [k > 0.0 for k in kappa.tolist()]
        n_active = sum(active)
        offset_h = rot @ self.offset
        integrated = None
        if n_active:
            step_h = (q_human - v_prev) @ rot.T
            integrated = offset_h + np.cumsum(dt * kappa * step_h, axis=0)
            if n_active == len(active):
                return integrated, 0.0
        if self._decay is not None:
            decayed = offset_h * self._decay
            rate: np.ndarray | float = -decayed / tau
        else:
            decayed = np.broadcast_to(offset_h, v_prev.shape).copy()
            rate = 0.0
        if integrated is None:
            return decayed, rate
        # the active axes integrate (no recovery rate), the released ones decay
        cols = [j for j, on in enumerate(active) if on]
        decayed[:, cols] = integrated[:, cols]
        if isinstance(rate, np.ndarray):  # without a decay there is no rate to zero
            rate[:, cols] = 0.0
        return decayed, rate

    def _reference(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(N + 1, 3) reference pose and velocity at the tick and its N stages (one call each).

        With the compiled window these are views of the tick map's input, rewritten every tick.
        """
        window = self._window
        if window is not None:
            window(t)
            return window.pose, window.vel
        times = t + self._times
        if self._plain_reference:  # dancempc's Reference: (n, 3) float arrays already
            return self.reference.window(times)
        n = times.size
        pose = np.asarray(self.reference.pose(times), dtype=float).reshape(n, 3)
        vel = np.asarray(self.reference.velocity(times), dtype=float).reshape(n, 3)
        return pose, vel

    # -------------------------------------------------------------------------------- step
    def step(self, inp: CorrectorInput) -> CorrectorOutput:
        """One control tick: update the offset, solve the QP, fall back if needed."""
        # 3-vector checks and flags on Python floats (a NumPy call on 3 numbers costs ~1-3 us)
        cfg, dt = self.config, self.dt_s
        t = float(inp.t_s)
        pose = np.asarray(inp.pose, dtype=float)
        q_human = np.asarray(inp.q_human, dtype=float)
        active = np.asarray(inp.human_active, dtype=bool)
        if all_finite(q_human):
            k1 = float(cfg.k1)
            flags = [k1 if on else 0.0 for on in active.tolist()]
        else:
            q_human = np.zeros(3)
            flags = [0.0, 0.0, 0.0]
        kappa = np.array(flags)
        ref_pose, ref_vel = self._reference(t)
        pose_list = pose.tolist()
        measured_ok = all_finite_list(pose_list) and (
            cfg.velocity_state == "command" or all_finite(np.asarray(inp.velocity, dtype=float))
        )
        theta0 = pose_list[2] if measured_ok else self._theta_prev
        tm = self._tick_map
        rot: np.ndarray | None = None  # world -> body at theta0, made where it is needed
        if measured_ok and tm is not None:
            # the tick map updates the offset (from this one) and shifts the reference now
            sol, prm = self._solve(t, pose, inp, kappa, q_human, ref_pose, ref_vel, None)
            out = tm.offset_out
            self.offset = out[0:3].copy()
            pose_ref_now = out[3:6].copy()
        else:
            rot = rotation_world_to_body(theta0)
            self._update_offset(kappa, q_human, ref_vel[0], rot, flags)
            pose_ref_now = ref_pose[0] + self.offset
            if measured_ok:
                sol, prm = self._solve(t, pose, inp, kappa, q_human, ref_pose, ref_vel, rot)
            else:
                sol, prm = None, None
        if self.fault_injector is not None and sol is not None:
            forced = self.fault_injector(self.tick, sol)
            if forced is not None:
                sol = forced
        accepted = sol is not None and prm is not None and self._acceptable(sol, prm)
        extras: dict[str, Any] = {}
        tail = None
        if accepted:
            assert sol is not None and prm is not None
            u0 = sol.inputs[0]
            if self._tail is not None:  # the command, the guard and the ratios in one call
                tail = self._tail
                if not self._tail_done:  # (the native step evaluated it on this solve)
                    raw = tail.raw
                    raw[0:3] = u0
                    raw[3:6] = prm.x0[3:6]
                    raw[6] = theta0
                    self._fill_tail()
                    tail.evaluate()
                cmd = tail.cmd
            else:
                cmd_h = prm.x0[3:6] + dt * u0
                assert rot is not None  # (no tail: no tick map)
                cmd = rot.T @ cmd_h
            # (the native step's inputs are a view of a fresh copy of DAQP's x)
            inputs = sol.inputs if self._tail_done else sol.inputs.copy()
            self.last_plan = MpcPlan(t, self.qp, pose.copy(), prm.x0, inputs, prm.pose_ref, theta0)
            self._plan_age = 0
            self.consecutive_failures = 0
            fallback = ""
        else:
            self.n_solver_failures += 1
            self.consecutive_failures += 1
            self._plan_age += 1
            if (
                self.last_plan is not None
                and self.consecutive_failures <= self._max_fallback_ticks
                and self._plan_age < cfg.horizon
                and measured_ok
            ):
                cmd = self.last_plan.commands[self._plan_age].copy()
                fallback = "shifted_plan"
            else:
                cmd = None
                fallback = "brake"
            self.fallback_counts[fallback] += 1
            if sol is not None:
                logger.debug("MPC tick %d: status %s, fallback %s", self.tick, sol.status, fallback)
        torso_next = None
        if tail is not None and all_finite_list(tail.cmd.tolist()):
            wheel, cmd_out, u_applied = tail.wheel.copy(), tail.cmd.copy(), tail.u.copy()
            clipped_, speed_ratio, accel_ratio = tail.ratios.tolist()
            clipped = clipped_ > 0.0
            if tail.n_torso:
                torso_next = tail.torso.copy()
        else:
            if rot is None:
                rot = rotation_world_to_body(theta0)
            wheel, clipped = self._guard(cmd, rot)
            cmd_out = rot.T @ (self._J_pinv @ wheel)
            if not np.isfinite(cmd_out).all():  # cannot happen; never send a NaN
                cmd_out = np.zeros(3)
                wheel = np.zeros_like(wheel)
            u_applied = (cmd_out - self.cmd_prev) / dt
            speed_ratio = float(np.abs(wheel).max()) / self._w_max
            accel_ratio = float(np.abs(wheel - self.wheel_prev).max()) / self._a_step
            if self._torso_d is not None:  # self-motion tilt of the applied acceleration
                a_d, b_d = self._torso_d  # (the tail does this with its own command)
                torso_next = a_d @ self.torso_state + b_d @ (rot @ u_applied)
        status = SolverStatus.INVALID_INPUT if sol is None else sol.status
        solve_time_s = 0.0 if sol is None else sol.solve_time_s
        iterations = 0 if sol is None else sol.iterations
        # the result object is made when read (most runs never read it): its fields' order
        self._last_result = None
        self._last_result_fields = (
            accepted, u_applied, cmd_out.copy(), self.last_plan, status, solve_time_s,
            iterations, fallback, clipped, speed_ratio, accel_ratio, extras,
        )  # fmt: skip
        self.u_prev = u_applied
        self._theta_prev = theta0
        if torso_next is not None:
            self.torso_state = torso_next
        self.cmd_prev = cmd_out.copy()
        self.wheel_prev = wheel.copy()
        self.tick += 1
        return CorrectorOutput(cmd_out, pose_ref_now, solve_time_s, status, iterations, fallback)

    @property
    def last_result(self) -> MpcStepResult | None:
        """What the last tick decided (None before the first; made on first read)."""
        if self._last_result is None and self._last_result_fields is not None:
            self._last_result = MpcStepResult(*self._last_result_fields)
        return self._last_result

    # ----------------------------------------------------------------------------- pieces
    def applied(self, cmd_world: np.ndarray) -> None:
        """Tell the corrector the command the base really got this tick.

        After the passivity controller and the supervisor, the next prediction starts from it,
        not from the corrector's own command.
        """
        cmd = np.asarray(cmd_world, dtype=float)
        if np.all(np.isfinite(cmd)):
            self.cmd_prev = cmd.copy()
            self.wheel_prev = self._J @ rotation_world_to_body(self._theta_prev) @ cmd

    def set_partner(
        self,
        offset_world: np.ndarray | None,
        velocity_world: np.ndarray | None = None,
        stiffness_n_per_m: float = 0.0,
    ) -> None:
        """The partner's predicted hand for the next tick's interaction-force objective.

        ``offset_world`` (2,) is where the estimated partner impedance puts the force-free
        position relative to the base now [m], ``velocity_world`` (2,) the partner's velocity
        [m/s], ``stiffness_n_per_m`` their estimated stiffness ``K``: stage ``k`` of the horizon
        is pulled toward ``p* = p + offset + velocity * k dt`` with the weight
        ``w_f = min(w_force K^2, w_force_position_max)`` (the force ``K |p - p*|`` the partner
        would feel, squared), the reference with ``w_position + w_force_position_max - w_f``.
        None (or non-finite values) clears it: the stages are then pulled toward the reference.
        """
        if offset_world is None:
            self._partner = None
            return
        offset = np.asarray(offset_world, dtype=float)[:2]
        vel = np.zeros(2) if velocity_world is None else np.asarray(velocity_world, float)[:2]
        k = float(stiffness_n_per_m)
        if not (np.isfinite(offset).all() and np.isfinite(vel).all() and math.isfinite(k)):
            self._partner = None
            return
        w_f = min(self.config.w_force * k * k, self.config.w_force_position_max)
        self._partner = (offset.copy(), vel.copy(), max(w_f, 0.0))

    def _params(
        self,
        t: float,
        pose: np.ndarray,
        inp: CorrectorInput,
        kappa: np.ndarray,
        q_human: np.ndarray,
        ref_pose: np.ndarray,
        ref_vel: np.ndarray,
        rot: np.ndarray,
    ) -> QpParams:
        """The QP parameters of this tick, heading frame (reference at the tick and stages)."""
        cfg, N = self.config, self.config.horizon
        offsets_h, recovery_h = self._predict_offsets(kappa, q_human, ref_vel[:-1], rot)
        ref_pose, ref_vel = ref_pose[1:], ref_vel[1:]
        theta0 = float(pose[2])
        r2 = rot[:2, :2]
        pose_ref_h = np.empty((N, 3))
        pose_ref_h[:, :2] = (ref_pose[:, :2] - pose[:2]) @ r2.T + offsets_h[:, :2]
        dth = ref_pose[:, 2] + offsets_h[:, 2] - theta0
        two_pi = self._two_pi
        dth -= two_pi * round(float(dth[0]) / two_pi)
        pose_ref_h[:, 2] = dth
        if cfg.w_force > 0.0 and self._partner is not None:
            offset, vel, w_f = self._partner
            p_star = (offset + self._stage_times[:, None] * vel) @ r2.T  # heading frame
            share = w_f / self._w_position_total
            pose_ref_h[:, :2] += share * (p_star - pose_ref_h[:, :2])
        v0 = self.cmd_prev if cfg.velocity_state == "command" else np.asarray(inp.velocity, float)
        x0 = np.zeros(NX)
        x0[3:6] = rot @ v0
        if self.heading == "frozen":  # not a QP parameter: one shared read-only zero vector
            theta_lin = self._theta_lin0
        elif self.heading == "plan" and self.last_plan is not None:
            theta_lin = self._theta_from_plan(self.last_plan, theta0)
        else:  # plan (no plan yet) or reference
            theta_lin = np.zeros(N)
            theta_lin[1:] = dth[:-1]
        v_human = np.empty((N, 3))
        v_human[:] = rot @ q_human  # held over the horizon
        return QpParams(
            x0=x0,
            pose_ref=pose_ref_h,
            v_des=ref_vel @ rot.T + recovery_h,
            v_human=v_human,
            kappa=kappa,
            theta_lin=theta_lin,
            wheel_prev=self.wheel_prev,
            u_prev=rot @ self.u_prev,
            speed_limit=self.speed_limit_mps,
            floor_frame=np.array([pose[0], pose[1], rot[0, 0], rot[0, 1]])
            if self.qp.has_floor
            else _NO_FLOOR,
            torso_state=self.torso_state,
        )

    def _solve(
        self,
        t: float,
        pose: np.ndarray,
        inp: CorrectorInput,
        kappa: np.ndarray,
        q_human: np.ndarray,
        ref_pose: np.ndarray,
        ref_vel: np.ndarray,
        rot: np.ndarray | None,
    ) -> tuple[QpSolution, QpParams | _TickParams]:
        prm: QpParams | _TickParams
        packed: np.ndarray
        tm = self._tick_map
        step = self._native_step if self.fault_injector is None else None
        self._tail_done = False
        if step is not None:
            # the tick map, DAQP and the step tail in one C call (the same numbers): their
            # inputs here, the parameters copied after it
            self._fill_tick_map(pose, inp, kappa, q_human, ref_pose, ref_vel)
            self._fill_tail()
        elif tm is not None:
            prm = self._evaluate_tick_map(pose, inp, kappa, q_human, ref_pose, ref_vel)
            # the form's own r (DAQP), else a copy: a backend may keep the vector it was given
            packed = tm.R if tm.form is not None else tm.R.copy()
        else:
            assert rot is not None  # (the NumPy path's rotation)
            prm = self._params(t, pose, inp, kappa, q_human, ref_pose, ref_vel, rot)
            self.last_params = prm
            packed = self.qp.pack(prm)
        start = self.clock()  # with the native step, the map and the tail are timed too
        try:
            if step is not None:
                sol, self._tail_done = self.backend.solve_step(step)  # type: ignore[attr-defined]
            elif tm is not None and tm.form is not None:
                sol = self.backend.solve(packed, evaluated=True)  # type: ignore[call-arg]
            else:
                sol = self.backend.solve(packed)
        except Exception as error:  # a backend crash is a failed tick, not a crashed robot
            logger.warning("MPC backend %s raised %r", self.backend.name, error)
            n = self.qp.N
            sol = QpSolution(
                False,
                np.full(1, np.nan),
                np.full((n, 3), np.nan),
                SolverStatus.ERROR,
                0,
                0.0,
                raw_status=repr(error),
            )
        sol.solve_time_s = self.clock() - start  # the corrector's clock judges the budget
        if step is not None:
            if step.map_failed:  # (cannot happen) the offset as NumPy updates it, where the
                # map would have put it: nothing was solved, the tick falls back
                rot = rotation_world_to_body(float(pose[2]))
                self._update_offset(kappa, q_human, ref_vel[0], rot)
                assert tm is not None
                tm.offset_out[0:3] = self.offset
                tm.offset_out[3:6] = ref_pose[0] + self.offset
            prm = self._tick_params()
        return sol, prm

    def _theta_from_plan(self, plan: MpcPlan, theta0: float) -> np.ndarray:
        """(N,) heading linearisation from the last plan, shifted by its age, relative to theta0."""
        N = self.config.horizon
        idx = np.minimum(np.arange(N) + self._plan_age + 1, N)
        theta_lin = plan.states[idx, 2] - theta0
        theta_lin -= 2.0 * math.pi * np.round(theta_lin / (2.0 * math.pi))
        theta_lin[0] = 0.0
        return theta_lin

    def _evaluate_tick_map(
        self,
        pose: np.ndarray,
        inp: CorrectorInput,
        kappa: np.ndarray,
        q_human: np.ndarray,
        ref_pose: np.ndarray,
        ref_vel: np.ndarray,
    ) -> _TickParams:
        """:meth:`_params` and :meth:`MpcQp.pack` and the form's update, in one CasADi call."""
        self._fill_tick_map(pose, inp, kappa, q_human, ref_pose, ref_vel)
        assert self._tick_map is not None
        self._tick_map.evaluate()
        return self._tick_params()

    def _fill_tick_map(
        self,
        pose: np.ndarray,
        inp: CorrectorInput,
        kappa: np.ndarray,
        q_human: np.ndarray,
        ref_pose: np.ndarray,
        ref_vel: np.ndarray,
    ) -> None:
        """The tick map's input of this tick (:meth:`_evaluate_tick_map`, or the native step)."""
        tm = self._tick_map
        assert tm is not None
        raw = tm.raw
        if self._map_slices_of is not tm:  # the map's input layout, looked up once
            sl = tm.slices
            self._map_slices = (
                sl["ref_pose"], sl["ref_vel"], sl["wheel_prev"], sl["u_prev"],
                sl["speed_limit"].start, sl.get("theta_lin"), sl.get("theta_from_ref"),
                sl.get("partner"), sl.get("torso"),
            )  # fmt: skip
            self._map_slices_of = tm
        (
            sl_pose, sl_vel, sl_wheel, sl_u, i_speed, sl_theta, sl_from_ref, sl_partner, sl_torso
        ) = self._map_slices  # fmt: skip
        raw[0:3] = pose
        raw[3:6] = self.cmd_prev if self.config.velocity_state == "command" else inp.velocity
        raw[6:9] = self.offset
        raw[9:12] = kappa
        raw[12:15] = q_human
        window = self._window
        if window is None or ref_pose is not window.pose or ref_vel is not window.vel:
            raw[sl_pose] = ref_pose.reshape(-1)
            raw[sl_vel] = ref_vel.reshape(-1)
        raw[sl_wheel] = self.wheel_prev
        raw[sl_u] = self.u_prev
        raw[i_speed] = self.speed_limit_mps
        if sl_theta is not None:
            if self.heading == "plan" and self.last_plan is not None:
                raw[sl_theta] = self._theta_from_plan(self.last_plan, float(pose[2]))
                raw[sl_from_ref] = 0.0
            else:
                raw[sl_from_ref] = 1.0
        if sl_partner is not None:
            if self._partner is not None:
                offset, vel, w_f = self._partner
                raw[sl_partner] = (*offset, *vel, w_f / self._w_position_total)
            else:
                raw[sl_partner] = 0.0
        if sl_torso is not None:
            raw[sl_torso] = self.torso_state

    def _fill_tail(self) -> None:
        """The step tail's inputs of the corrector's state (previous wheels, command, torso)."""
        tail = self._tail
        assert tail is not None
        nw, raw = tail.n_wheels, tail.raw
        raw[7 : 7 + nw] = self.wheel_prev
        raw[7 + nw : 10 + nw] = self.cmd_prev
        if tail.n_torso:
            raw[10 + nw :] = self.torso_state

    def _tick_params(self) -> _TickParams:
        """The parameters of the tick map's last evaluation (a copy: the next one overwrites)."""
        assert self._tick_map is not None
        full = self._tick_map.P.copy()
        self._last_params = None
        self._last_full = full
        return _TickParams(full, self.qp.N)

    def _acceptable(self, sol: QpSolution, prm: QpParams | _TickParams) -> bool:
        if not sol.found or not sol.status.usable:
            return False
        if not self._tail_done and not all_finite(sol.inputs):  # (the native step checked)
            return False
        if sol.solve_time_s > self.solver_config.time_budget_s:
            return False
        if sol.status == SolverStatus.SOLVED_INACCURATE:
            cmd_h = prm.x0[3:6] + self.dt_s * sol.inputs[0]
            wheel = self._J @ cmd_h
            a_lim = self.drive.wheel_accel_limit_radps2 * self.dt_s
            if np.max(np.abs(wheel - self.wheel_prev)) > a_lim * (1.0 + _FEASIBILITY_TOL):
                return False
        return True

    def _guard(self, cmd: np.ndarray | None, rot: np.ndarray) -> tuple[np.ndarray, bool]:
        """Wheel speeds of a command after the limit guard (None = brake); and if it acted."""
        w_max, a_step = self._w_max, self._a_step
        prev = self.wheel_prev
        if cmd is None or not np.isfinite(cmd).all():
            peak = float(np.abs(prev).max())
            scale = max(0.0, 1.0 - a_step / peak) if peak > 0.0 else 0.0
            return prev * scale, False
        wheel = self._J @ (rot @ cmd)
        clipped = False
        peak = float(np.abs(wheel).max())
        if peak > w_max * (1.0 + 1e-12):
            wheel = wheel * (w_max / peak)
            clipped = True
        delta = wheel - prev
        peak = float(np.abs(delta).max())
        if peak > a_step * (1.0 + 1e-12):
            wheel = prev + delta * (a_step / peak)
            clipped = True
        return wheel, clipped
