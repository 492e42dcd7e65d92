"""The safety supervisor: every command passes through it between the corrector and the wheels.

Rules, applied each control tick in this order (values in :class:`~dancempc.config.SafetyConfig`,
with their sources there and in ``docs/safety.md``):

1. **Command watchdog.** A command is *fresh* when it is finite, the corrector's status is a
   success (``none`` for the paper corrector, ``solved`` / ``solved_inaccurate`` for the MPC) and
   the corrector did not fall back. A stale tick drives the corrector's own finite fallback
   command (e.g. the MPC's shifted previous plan after a late solve), or else holds the last
   wheel speeds sent. A *solver failure* is a failure status, a non-finite result or a fallback
   of the corrector (its solve failed or was late). After more than ``solver_fault_s`` of
   consecutive ticks of solver failure, or more than ``watchdog_s`` of consecutive stale ticks
   for any reason (the backstop for a command that is merely missing; both in seconds, counted
   in whole ticks: the same time at every control rate), the base brakes to a stop at the maximum
   deceleration. A non-finite value never reaches the drive.
2. **Force limits** (ISO/TS 15066 Annex A) on the *estimated* planar human force
   ``hypot(fx, fy)``: above ``transient_force_n`` at any tick (or about to be: the estimate
   extrapolated by its rate over ``transient_lookahead_s`` above it, since the torso's tilt, and
   so the estimate, lags a shove by ~0.2 s; the rate is the change over
   ``transient_rate_window_s``, whatever the control rate), or above
   ``quasi_static_fraction x quasi_static_force_n`` for more than ``quasi_static_time_s``, the
   robot stops (latched). The stop releases once the estimate has stayed below
   ``release_force_n``, with no estimator fault and fresh commands, for ``restart_hold_s``.
3. **Estimator health.** Signs of a fault: the filter not finite / not positive definite, a
   covariance reset or a saturated sample in the tick, no usable (finite, unsaturated) sample for
   ``sample_timeout_s``, a non-finite force estimate, an implausible gyro bias estimate
   (``> max_gyro_bias_radps``) or torso angle estimate (``> max_tilt_rad``). A fault stays
   active ``fault_hold_s`` after its last sign; while active the speed is reduced, and a fault
   active for ``fault_stop_s`` stops the robot (latched like a force stop). No usable sample for
   ``imu_timeout_s`` (a dead IMU link on a robot) stops it at once (``imu_timeout``, latched).
4. **Speed limits.** Reduced speed (``reduced_speed_mps``, ``reduced_yaw_rate_radps``) for
   ``startup_reduced_s`` after the start, ``reduced_after_stop_s`` after a stop ends, and while a
   fault is active; otherwise the normal body limits. The whole twist is scaled, so the path's
   direction and curvature are kept.
5. **Wheel limits** of the drive, on the wheel-speed vector that reaches it: the vector is scaled
   to the speed limit (direction kept), then its change since the last tick is scaled to the
   acceleration limit. Braking scales the last wheel-speed vector down by exactly the
   acceleration limit per tick, so "maximum deceleration" itself respects the limit.

Each tick yields a :class:`SafetyDecision` whose :attr:`~SafetyDecision.state` string is logged in
the ``safety_state`` column: ``<mode>`` or ``<mode>:<reason>+<reason>...``, with mode one of
``normal``, ``reduced``, ``stop`` (``disabled`` when the supervisor is off) and the reasons listed
in :data:`REASONS`. The first tick of every intervention episode is logged once, with its reason.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dancempc.config import SafetyConfig, whole_ticks
from dancempc.correctors.status import SolverStatus
from dancempc.floats import FLOAT64
from dancempc.robot.drive import Drive, rotation_world_to_body

__all__ = [
    "MODES",
    "REASONS",
    "STOP_REASONS",
    "SafetyDecision",
    "SafetyEvent",
    "SafetyInput",
    "SafetySupervisor",
    "intervention_count",
    "parse_state",
    "stop_count",
]

log = logging.getLogger(__name__)

MODES = ("normal", "reduced", "stop", "disabled")
"""Modes of the supervisor, the part of ``safety_state`` before the colon."""

STOP_REASONS = (
    "force_transient",
    "force_quasi_static",
    "estimator_stop",
    "imu_timeout",
    "solver_fault",
    "watchdog",
)
"""Reasons that stop the robot (brake at the maximum deceleration, then hold zero)."""

REASONS = (
    *STOP_REASONS,
    "estimator_fault",
    "startup",
    "after_stop",
    "stale_command",
    "nonfinite_command",
    "body_speed",
    "yaw_rate",
    "wheel_speed",
    "wheel_accel",
)
"""Every reason that may appear in ``safety_state``.

- ``stale_command``: this tick's command is not fresh (held or the corrector's fallback).
- ``nonfinite_command``: the corrector returned a non-finite value (replaced).
- ``startup`` / ``after_stop`` / ``estimator_fault``: why the speed is reduced.
- ``body_speed`` / ``yaw_rate`` / ``wheel_speed`` / ``wheel_accel``: the limit that changed the
  command this tick.
"""

_NOT_COUNTED = frozenset({"startup"})
"""Reasons that are part of normal operation, not counted as interventions."""

_FLAG_SATURATED = 4
_FLAG_NAN = 2
_FLAG_REJECTED = 32  # EstimateFlag.REJECTED: an impossible value, not used (like NaN)
_FLAG_RESET = 16
_FLAG_UNUSABLE = _FLAG_NAN | _FLAG_SATURATED | _FLAG_REJECTED
_OK_STATUSES = frozenset(s for s in SolverStatus if s.ok)
_QUIET = ("startup", "after_stop", "body_speed", "yaw_rate", "wheel_speed", "wheel_accel")
"""The reasons a quiet tick may have (:meth:`SafetySupervisor.step_values`), one bit each."""
(
    _BIT_STARTUP,
    _BIT_AFTER_STOP,
    _BIT_BODY_SPEED,
    _BIT_YAW_RATE,
    _BIT_WHEEL_SPEED,
    _BIT_WHEEL_ACCEL,
) = (1 << i for i in range(len(_QUIET)))
_NO_DETAILS: dict[str, str] = {}
_MARGIN = 1.0 - 1e-9
"""Limits are applied with this factor, so rounding never lands a value above its limit."""
_MATERIAL = 1.0 + 1e-6
"""A clip is recorded as an intervention only when the value was this much above the limit (a
corrector that already respects the limit is clipped by the margin alone, silently)."""


@dataclass(slots=True)  # not frozen: a frozen __init__ costs 2x (issue 13)
class SafetyDecision:
    """The supervisor's output for one tick.

    Attributes
    ----------
    cmd_world
        The bounded velocity command (vx [m/s], vy [m/s], omega [rad/s]), world frame; finite.
    wheel_cmd_radps
        The wheel speeds it commands at this tick's heading [rad/s].
    mode
        ``normal``, ``reduced``, ``stop`` or ``disabled``.
    reasons
        The active reasons (see :data:`REASONS`), sorted as in :data:`REASONS`.
    """

    cmd_world: np.ndarray
    wheel_cmd_radps: np.ndarray
    mode: str
    reasons: tuple[str, ...] = ()

    @property
    def state(self) -> str:
        """``mode`` or ``mode:reason+reason`` (the ``safety_state`` column)."""
        return self.mode if not self.reasons else f"{self.mode}:{'+'.join(self.reasons)}"


@dataclass(frozen=True)
class SafetyEvent:
    """The first tick of an intervention episode.

    Attributes
    ----------
    t_s
        Music time [s].
    reason
        One of :data:`REASONS`.
    detail
        A sentence with the measured value that caused it.
    """

    t_s: float
    reason: str
    detail: str = ""


@dataclass
class _Health:
    n_samples: int = 0
    n_usable: int = 0
    flags: int = 0


@dataclass
class _Latch:
    reason: str = ""
    clear_s: float = 0.0
    details: dict[str, str] = field(default_factory=dict)


@dataclass(slots=True)  # not frozen: a frozen __init__ costs 2x (issue 13)
class SafetyInput:
    """What the supervisor judges at one control tick.

    Attributes
    ----------
    t_s
        Music time [s].
    theta_rad
        The base heading the command will be applied at [rad].
    cmd_world
        The corrector's velocity command (vx, vy, omega), world frame (anything: it is checked).
    status
        The corrector's :class:`~dancempc.correctors.status.SolverStatus` (a text is parsed;
        an unknown one is a failure).
    fallback
        The corrector's fallback (``""`` when it did not fall back).
    force_body
        The estimated human force (fx [N], fy [N], tz [N m]), body frame.
    estimator_healthy
        ``healthy`` of the attitude estimator after the samples observed since the last tick.
    bias_radps
        The estimator's gyro bias estimates [rad/s] (plausibility check), or None.
    torso_rad
        The estimated relative torso angles (roll, pitch, twist) [rad] (plausibility check), or
        None.
    fault_signs
        Signs of a sensor fault found outside the estimator (e.g. by a stuck-sensor detector),
        one sentence each; each counts like an estimator-fault sign (rule 3).
    rot_world_to_body
        The caller's (3, 3) world -> body rotation at ``theta_rad`` (a finite heading), if it has
        it; else the supervisor makes it (the same numbers: :func:`rotation_world_to_body`).
    jacobian_world
        The caller's (n_wheels, 3) ``drive.jacobian_body @ rot_world_to_body``, if it has it
        (with ``rot_world_to_body`` only); else the supervisor makes it.
    """

    t_s: float
    theta_rad: float
    cmd_world: Any
    status: SolverStatus | str = SolverStatus.NONE
    fallback: str = ""
    force_body: Any = (0.0, 0.0, 0.0)
    estimator_healthy: bool = True
    bias_radps: Any = None
    torso_rad: Any = None
    fault_signs: tuple[str, ...] = ()
    rot_world_to_body: np.ndarray | None = None
    jacobian_world: np.ndarray | None = None


@dataclass(slots=True)
class _Tick:
    """What the rules found so far in one tick (scratch, one per :meth:`SafetySupervisor.step`)."""

    t: float
    theta: float
    reasons: set[str] = field(default_factory=set)
    details: dict[str, str] = field(default_factory=dict)
    cmd: np.ndarray | None = None
    finite: bool = False
    status_ok: bool = False
    fallback: bool = False
    fresh: bool = False
    brake_reason: str = ""
    force_ok: bool = True
    f_planar: float = 0.0
    fault_active: bool = False
    stop_reason: str = ""
    mode: str = "normal"
    rot: np.ndarray | None = None
    """World -> body rotation at ``theta`` (computed once a tick)."""


class SafetySupervisor:
    """Bounds every command before it reaches the drive (rules in the module docstring).

    Parameters
    ----------
    config
        The ``safety`` section.
    drive
        The drive whose wheel-speed and wheel-acceleration limits apply.
    dt_s
        Control period [s].
    """

    def __init__(self, config: SafetyConfig, drive: Drive, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a positive finite control period [s], got {dt_s!r}")
        self.config = config
        self.drive = drive
        self.dt_s = float(dt_s)
        self._jac = drive.jacobian_body
        self._pinv = np.linalg.pinv(self._jac)
        self._w_max = drive.wheel_speed_limit_radps * _MARGIN
        self._a_step = drive.wheel_accel_limit_radps2 * self.dt_s * _MARGIN
        self._qs_ticks = int(math.floor(config.quasi_static_time_s / self.dt_s + 1e-9))
        # limits in seconds, counted in ticks: the same time at every control rate
        self._watchdog_limit = whole_ticks(config.watchdog_s, self.dt_s)
        self._solver_fault_limit = whole_ticks(config.solver_fault_s, self.dt_s)
        # the force's rate over a fixed time, not over one tick (rule 2)
        self._rate_ticks = max(1, int(round(config.transient_rate_window_s / self.dt_s)))
        self._rate_window_s = self._rate_ticks * self.dt_s
        self._qs_limit_n = config.quasi_static_fraction * config.quasi_static_force_n
        self.reset()

    # ------------------------------------------------------------------------------ state
    def applied(self, wheel_speeds_radps: np.ndarray) -> None:
        """The wheel speeds the base really got this tick, if a later stage changed them.

        (The compliant stop of :mod:`dancempc.following` moves a stopped robot with a pull.) The
        next tick's acceleration bound and the yield test start from them.
        """
        wheels = np.asarray(wheel_speeds_radps, dtype=float)
        prev: np.ndarray = self.wheel_prev_radps
        if wheels.shape == prev.shape and np.isfinite(wheels).all():
            self._wheel_prev = wheels.copy()

    def reset(self, wheel_speeds_radps: np.ndarray | None = None) -> None:
        """Start over at rest (or at the given wheel speeds), before music time 0."""
        n = self.drive.n_wheels
        self._wheel_prev = (
            np.zeros(n) if wheel_speeds_radps is None else np.asarray(wheel_speeds_radps, float)
        )
        self._health = _Health()
        self._since_usable_s = 0.0
        self._fault_last_sign_s: float | None = None
        self._fault_since_s: float | None = None
        self._over_ticks = 0
        # the planar force estimates of the last _rate_ticks ticks, oldest first (0 before start)
        self._f_history: deque[float] = deque([0.0] * self._rate_ticks, self._rate_ticks)
        self._stale_ticks = 0
        self._solver_fault_ticks = 0
        self._latch: _Latch | None = None
        self._release_since_s: float | None = None
        self._reduced_until_s = -math.inf
        self._previous_reasons: AbstractSet[str] = frozenset()
        self._previous_mode = "normal"
        self.events: list[SafetyEvent] = []
        """The first tick of every intervention episode."""
        self.stops = 0
        """Number of stop episodes so far."""

    @property
    def wheel_prev_radps(self) -> np.ndarray:
        """The wheel speeds sent at the last tick [rad/s]."""
        return self._wheel_prev.copy()

    @property
    def stopped(self) -> bool:
        """True while a latched stop (force or estimator) holds."""
        return self._latch is not None

    # ---------------------------------------------------------------------------- inputs
    def observe_sample(self, flags: int) -> None:
        """Record one IMU sample the estimator processed, with its flags (``EstimateFlag``)."""
        h = self._health
        h.n_samples += 1
        bits = int(flags)
        h.flags |= bits
        if not bits & _FLAG_UNUSABLE:
            h.n_usable += 1

    def observe_usable(self, n: int) -> None:
        """:meth:`observe_sample` of ``n`` samples without a flag (the compiled sample path)."""
        h = self._health
        h.n_samples += n
        h.n_usable += n

    def step(self, inp: SafetyInput) -> SafetyDecision:
        """Bound one command: the rules of the module docstring, one method each, in order."""
        theta = float(inp.theta_rad) if math.isfinite(float(inp.theta_rad)) else 0.0
        rot, jac_world = inp.rot_world_to_body, inp.jacobian_world
        if rot is None or theta != inp.theta_rad:  # none given, or not at this heading
            rot, jac_world = rotation_world_to_body(theta), None
        tick = _Tick(t=float(inp.t_s), theta=theta, rot=rot)
        self._rule_command(inp, tick)
        self._rule_force(inp, tick)
        self._rule_estimator(inp, tick)
        self._rule_imu_timeout(tick)
        self._rule_release(tick)
        if not self.config.enabled:
            return self._pass_through(tick)
        if tick.stop_reason:
            wheel = self._rule_stop(tick)
        else:
            target = self._rule_speed(tick)
            if jac_world is None:
                jac_world = self._jac @ rot
            wheel = self._rule_wheels(jac_world @ target, tick)
        return self._decide(tick, wheel)

    def step_values(
        self,
        t: float,
        theta: float,
        cmd: np.ndarray,
        status: SolverStatus,
        fallback: str,
        force: np.ndarray,
        healthy: bool,
        bias: np.ndarray | None,
        torso: np.ndarray | None,
        fault_signs: tuple[str, ...],
        rot: np.ndarray,
        jac_world: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, str, str]:
        """:meth:`step` of ``SafetyInput(t, theta, cmd, ...)`` without its objects (issue 13).

        Returns ``(cmd_world, wheel_cmd_radps, mode, state)`` (the controller's compiled tick).

        ``theta`` must be finite, ``rot`` and ``jac_world`` this tick's at it
        (:func:`~dancempc.robot.drive.rotation_world_to_body`, ``drive.jacobian_body @ rot``). A
        quiet tick (the supervisor on, no latch, a fresh finite command, a finite force no limit
        is near, no sign of an estimator fault nor one held) runs here, its logic on floats and
        its products NumPy's: the same rules on the same state, the same numbers bit for bit
        (the rules compare wheel speeds exactly: a brake's last step, an acceleration clip); any
        other tick runs :meth:`step` itself, decided before anything changes.
        """
        cfg = self.config
        quiet = (
            cfg.enabled
            and self._latch is None
            and not fault_signs
            and not fallback
            and status in _OK_STATUSES
            and healthy
            and type(cmd) is np.ndarray
            and cmd.dtype is FLOAT64
            and cmd.shape == (3,)
            and type(force) is np.ndarray
            and force.dtype is FLOAT64
            and force.shape == (3,)
        )
        if quiet:
            cx, cy, cz = cmd.tolist()
            fx, fy, fz = force.tolist()
            h = self._health
            since = 0.0 if h.n_usable else self._since_usable_s + self.dt_s
            f_planar = math.hypot(fx, fy)
            history = self._f_history
            rate = (f_planar - history[0]) / self._rate_window_s
            t_last = self._fault_last_sign_s
            quiet = (
                math.isfinite(cx + cy + cz)
                and math.isfinite(fx + fy + fz)
                and not f_planar > self._qs_limit_n
                and not f_planar > cfg.transient_force_n
                and not f_planar + max(rate, 0.0) * cfg.transient_lookahead_s
                > cfg.transient_force_n
                and not h.flags & (_FLAG_RESET | _FLAG_SATURATED)
                and not since > cfg.sample_timeout_s + 1e-12
                and not since > cfg.imu_timeout_s + 1e-12
                and (bias is None or _peak_abs(bias) <= cfg.max_gyro_bias_radps)
                and (torso is None or _peak_abs(torso) <= cfg.max_tilt_rad)
                and (t_last is None or not t - t_last <= cfg.fault_hold_s)
            )
        if not quiet:
            decision = self.step(
                SafetyInput(
                    t, theta, cmd, status, fallback, force, healthy, bias, torso, fault_signs,
                    rot, jac_world,
                )
            )  # fmt: skip
            return decision.cmd_world, decision.wheel_cmd_radps, decision.mode, decision.state
        # rule 1: fresh; rule 2: no limit near (the quasi-static timer at zero)
        self._stale_ticks = 0
        self._solver_fault_ticks = 0
        self._over_ticks = 0
        history.append(f_planar)
        # rule 3: no sign, no fault held
        h.n_samples = h.n_usable = h.flags = 0
        self._since_usable_s = since
        self._fault_since_s = None
        # rule 4: the speed limits (_rule_speed, _limit_body)
        mask = 0
        if self._previous_mode == "stop":
            self._reduced_until_s = t + cfg.reduced_after_stop_s
        reduced = False
        if t < cfg.startup_reduced_s:
            mask |= _BIT_STARTUP
            reduced = True
        if t < self._reduced_until_s:
            mask |= _BIT_AFTER_STOP
            reduced = True
        v_lim = cfg.reduced_speed_mps if reduced else cfg.speed_limit_mps
        w_lim = cfg.reduced_yaw_rate_radps if reduced else cfg.yaw_rate_limit_radps
        mode = "reduced" if reduced else "normal"
        speed = math.hypot(cx, cy)
        scale = 1.0
        if speed > v_lim:
            scale = v_lim / speed
            if speed > v_lim * _MATERIAL:
                mask |= _BIT_BODY_SPEED
        yaw = abs(cz)
        if yaw > w_lim:
            scale = min(scale, w_lim / yaw)
            if yaw > w_lim * _MATERIAL:
                mask |= _BIT_YAW_RATE
        target = cmd * scale if scale < 1.0 else cmd
        # rule 5: the wheel limits (_limit_wheels); NumPy's products, as the rules make them
        wheel = jac_world @ target
        peak = _peak_abs_items(wheel.tolist())
        if peak > self._w_max:
            wheel = wheel * (self._w_max / peak)
            if peak > self._w_max * _MATERIAL:
                mask |= _BIT_WHEEL_SPEED
        prev = self._wheel_prev
        peak = _peak_abs_items([w - p for w, p in zip(wheel.tolist(), prev.tolist(), strict=True)])
        if peak > self._a_step:
            wheel = prev + (wheel - prev) * (self._a_step / peak)
            if peak > self._a_step * _MATERIAL:
                mask |= _BIT_WHEEL_ACCEL
        # the decision (_decide): the world twist of the wheel speeds
        rot_t = rot.T
        cmd_a = rot_t @ (self._pinv @ wheel)
        if not _finite(cmd_a):  # cannot happen: every input was checked
            wheel = self._brake()
            cmd_a = rot_t @ (self._pinv @ wheel)
        wheel_a = wheel
        self._wheel_prev = wheel_a
        self._previous_mode = mode
        reasons, ordered = _QUIET_REASONS[mask]
        if reasons != self._previous_reasons:
            self._log_episodes(t, reasons, _NO_DETAILS)
        self._previous_reasons = reasons
        return cmd_a, wheel_a, mode, f"{mode}:{'+'.join(ordered)}" if ordered else mode

    # ----------------------------------------------------------------------------- rules
    def _rule_command(self, inp: SafetyInput, tick: _Tick) -> None:
        """Rule 1, the command watchdog: fresh, stale or non-finite; solver faults."""
        cmd = _as_vec3(inp.cmd_world)
        tick.cmd = cmd
        tick.finite = finite = cmd is not None and _finite(cmd)
        tick.status_ok = status_ok = SolverStatus.parse(inp.status).ok
        tick.fallback = fallback = bool(inp.fallback)
        tick.fresh = fresh = finite and status_ok and not fallback
        if not finite:
            tick.reasons.add("nonfinite_command")
        if fresh:
            self._stale_ticks = 0
        else:
            self._stale_ticks += 1
            tick.reasons.add("stale_command")
        # a failure status, a non-finite result, or the corrector's own fallback (failed or late)
        solver_failed = not (status_ok and finite) or fallback
        self._solver_fault_ticks = self._solver_fault_ticks + 1 if solver_failed else 0
        if solver_failed and self._solver_fault_ticks > self._solver_fault_limit:
            tick.brake_reason = "solver_fault"
            tick.details["solver_fault"] = (
                f"{self._solver_fault_ticks} ticks of solver failure (status {str(inp.status)!r}, "
                f"fallback {inp.fallback!r})"
            )
        elif self._stale_ticks > self._watchdog_limit:
            tick.brake_reason = "watchdog"
            tick.details["watchdog"] = f"no fresh finite command for {self._stale_ticks} ticks"

    def _rule_force(self, inp: SafetyInput, tick: _Tick) -> None:
        """Rule 2, force limits (ISO/TS 15066) on the estimated planar force: latch a stop."""
        cfg, dt, t = self.config, self.dt_s, tick.t
        force = _as_vec3(inp.force_body)
        tick.force_ok = force_ok = force is not None and _finite(force)
        f_planar = float(math.hypot(force[0], force[1])) if force_ok and force is not None else 0.0
        tick.f_planar = f_planar
        qs_limit = self._qs_limit_n
        over = f_planar > qs_limit
        if over and cfg.quasi_static_yield_speed_mps is not None and force is not None:
            # A force the robot is moving away from, along it, is not a clamp (ISO/TS 15066's
            # quasi-static contact traps a body part): the timer counts only while not yielding.
            v_body = self._pinv @ self._wheel_prev
            along = (v_body[0] * force[0] + v_body[1] * force[1]) / f_planar
            over = along < cfg.quasi_static_yield_speed_mps
        self._over_ticks = self._over_ticks + 1 if over else 0
        # over a fixed time window: over one tick, the rate of a step (a dead-band edge, one
        # noisy sample) grows with the control rate and at 1 kHz tripped a 30 N push
        history = self._f_history
        rate = (f_planar - history[0]) / self._rate_window_s if force_ok else 0.0
        history.append(f_planar)
        predicted = f_planar + max(rate, 0.0) * cfg.transient_lookahead_s
        if f_planar > cfg.transient_force_n:
            self._trip(
                "force_transient",
                t,
                f"estimated force {f_planar:.1f} N > {cfg.transient_force_n:.1f} N",
            )
        elif predicted > cfg.transient_force_n:
            self._trip(
                "force_transient",
                t,
                f"estimated force {f_planar:.1f} N rising at "
                f"{rate:.0f} N/s: {predicted:.1f} N > {cfg.transient_force_n:.1f} N within "
                f"{cfg.transient_lookahead_s:.2f} s",
            )
        elif self._over_ticks > self._qs_ticks:
            self._trip(
                "force_quasi_static",
                t,
                f"estimated force {f_planar:.1f} N > "
                f"{qs_limit:.1f} N for {self._over_ticks * dt:.2f} s",
            )

    def _rule_estimator(self, inp: SafetyInput, tick: _Tick) -> None:
        """Rule 3, estimator health: signs of a fault, reduced speed, a stop if it lasts."""
        cfg, t = self.config, tick.t
        h = self._health
        n_usable, flags = h.n_usable, h.flags
        h.n_samples = h.n_usable = h.flags = 0  # the next tick's samples
        self._since_usable_s = 0.0 if n_usable else self._since_usable_s + self.dt_s
        signs = []
        if not inp.estimator_healthy:
            signs.append("filter not finite / not positive definite")
        if flags & _FLAG_RESET:
            signs.append("covariance reset")
        if flags & _FLAG_SATURATED:
            signs.append("saturated sample")
        if self._since_usable_s > cfg.sample_timeout_s + 1e-12:
            signs.append(f"no usable IMU sample for {self._since_usable_s:.2f} s")
        if not tick.force_ok:
            signs.append("non-finite force estimate")
        if inp.bias_radps is not None:
            bias = _peak_abs(inp.bias_radps)
            if not bias <= cfg.max_gyro_bias_radps:  # also catches NaN
                signs.append(f"gyro bias estimate |{bias:.3g}| rad/s")
        if inp.torso_rad is not None:
            tilt = _peak_abs(inp.torso_rad)
            if not tilt <= cfg.max_tilt_rad:  # also catches NaN
                signs.append(f"torso angle estimate |{tilt:.3g}| rad")
        signs.extend(inp.fault_signs)
        if signs:
            self._fault_last_sign_s = t
        tick.fault_active = fault_active = (
            self._fault_last_sign_s is not None and t - self._fault_last_sign_s <= cfg.fault_hold_s
        )
        if fault_active:
            if self._fault_since_s is None:
                self._fault_since_s = t
            tick.reasons.add("estimator_fault")
            if signs:
                tick.details["estimator_fault"] = "; ".join(signs)
            if t - self._fault_since_s >= cfg.fault_stop_s - 1e-12:
                self._trip(
                    "estimator_stop",
                    t,
                    f"estimator fault for "
                    f"{t - self._fault_since_s:.2f} s ({'; '.join(signs) or 'held'})",
                )
        else:
            self._fault_since_s = None

    def _rule_imu_timeout(self, tick: _Tick) -> None:
        """Rule 3b: no usable IMU sample for ``imu_timeout_s`` (a dead link) stops at once."""
        limit = self.config.imu_timeout_s
        if self._since_usable_s > limit + 1e-12:
            self._trip(
                "imu_timeout",
                tick.t,
                f"no usable IMU sample for {self._since_usable_s:.2f} s "
                f"(> imu_timeout_s = {limit:g} s)",
            )

    def _rule_release(self, tick: _Tick) -> None:
        """Release a latched stop after ``restart_hold_s`` quiet; set the tick's stop reason.

        Quiet: a fresh command, no estimator fault, the force below ``release_force_n``. The stop
        reason is the latch's, else the watchdog's brake.
        """
        cfg, t = self.config, tick.t
        if self._latch is not None:
            quiet = (
                tick.fresh
                and not tick.fault_active
                and tick.force_ok
                and tick.f_planar < cfg.release_force_n
            )
            if quiet and t >= self._latch.clear_s:
                if self._release_since_s is None:
                    self._release_since_s = t
                if t - self._release_since_s >= cfg.restart_hold_s - 1e-12:
                    log.warning("safety: stop (%s) released at t=%.2f s", self._latch.reason, t)
                    self._latch = None
                    self._release_since_s = None
            else:
                self._release_since_s = None
        tick.stop_reason = self._latch.reason if self._latch is not None else tick.brake_reason

    def _rule_stop(self, tick: _Tick) -> np.ndarray:
        """A stop: brake at the maximum deceleration (the latch's reasons are reported)."""
        tick.reasons.add(tick.stop_reason)
        if self._latch is not None:
            tick.reasons.update(self._latch.details)
            for reason, detail in self._latch.details.items():
                tick.details.setdefault(reason, detail)
        wheel = self._brake()
        if _peak_abs(self._wheel_prev) > _peak_abs(wheel):
            tick.reasons.add("wheel_accel")
        tick.mode = "stop"
        if self._previous_mode != "stop":
            self.stops += 1
        return wheel

    def _rule_speed(self, tick: _Tick) -> np.ndarray:
        """Rule 4, speed limits: the body twist to command, reduced or normal limits applied."""
        cfg, t = self.config, tick.t
        if self._previous_mode == "stop":
            self._reduced_until_s = t + cfg.reduced_after_stop_s
        reduced = False
        if t < cfg.startup_reduced_s:
            tick.reasons.add("startup")
            reduced = True
        if t < self._reduced_until_s:
            tick.reasons.add("after_stop")
            reduced = True
        if tick.fault_active:
            reduced = True
        cmd = tick.cmd
        if tick.finite and cmd is not None and (tick.status_ok or tick.fallback):
            target = cmd  # fresh, or the corrector's own fallback (e.g. its shifted plan)
        else:
            target = _rot(tick).T @ (self._pinv @ self._wheel_prev)
        v_lim = cfg.reduced_speed_mps if reduced else cfg.speed_limit_mps
        w_lim = cfg.reduced_yaw_rate_radps if reduced else cfg.yaw_rate_limit_radps
        tick.mode = "reduced" if reduced else "normal"
        return self._limit_body(target, v_lim, w_lim, tick.reasons)

    def _rule_wheels(self, wheel: np.ndarray, tick: _Tick) -> np.ndarray:
        """Rule 5, wheel limits: speed scaled to its limit, then its change to the accel limit."""
        return self._limit_wheels(wheel, tick.reasons)

    def _pass_through(self, tick: _Tick) -> SafetyDecision:
        """The supervisor is off: the command passes (a non-finite one as zero)."""
        cmd = tick.cmd
        ok = tick.finite and cmd is not None
        j_world = self._jac @ _rot(tick)
        wheel = j_world @ cmd if ok and cmd is not None else self._wheel_prev * 0.0
        decision = SafetyDecision(
            cmd_world=cmd if ok and cmd is not None else np.zeros(3),
            wheel_cmd_radps=wheel,
            mode="disabled",
            reasons=_ordered(tick.reasons & {"nonfinite_command", "stale_command"}),
        )
        self._wheel_prev = wheel
        return decision

    def _decide(self, tick: _Tick, wheel: np.ndarray) -> SafetyDecision:
        """The decision of a tick from its wheel speeds; the episode log."""
        rot_t = _rot(tick).T
        cmd_out = rot_t @ (self._pinv @ wheel)
        if not _finite(cmd_out):  # cannot happen: every input was checked
            wheel = self._brake()
            cmd_out = rot_t @ (self._pinv @ wheel)
        self._wheel_prev = wheel
        self._previous_mode = tick.mode
        self._log_episodes(tick.t, tick.reasons, tick.details)
        return SafetyDecision(
            cmd_world=cmd_out, wheel_cmd_radps=wheel, mode=tick.mode, reasons=_ordered(tick.reasons)
        )

    # --------------------------------------------------------------------------- pieces
    def _trip(self, reason: str, t: float, detail: str) -> None:
        """Latch a stop (the first reason is kept until it is released)."""
        if self._latch is None:
            self._latch = _Latch(reason=reason, clear_s=t, details={reason: detail})
            self._release_since_s = None
        else:
            self._latch.details.setdefault(reason, detail)

    def _brake(self) -> np.ndarray:
        """The last wheel speeds scaled down by the acceleration limit (direction kept)."""
        prev = self._wheel_prev
        peak = _peak_abs(prev)
        if peak <= self._a_step:
            return np.zeros_like(prev)
        return prev * (1.0 - self._a_step / peak)

    def _limit_body(
        self, cmd: np.ndarray, v_lim: float, w_lim: float, reasons: set[str]
    ) -> np.ndarray:
        vx, vy, omega = cmd.tolist()  # (a float (3,) array) the limits on floats
        speed = math.hypot(vx, vy)
        scale = 1.0
        if speed > v_lim:
            scale = v_lim / speed
            if speed > v_lim * _MATERIAL:
                reasons.add("body_speed")
        yaw = abs(omega)
        if yaw > w_lim:
            scale = min(scale, w_lim / yaw)
            if yaw > w_lim * _MATERIAL:
                reasons.add("yaw_rate")
        return cmd * scale if scale < 1.0 else cmd

    def _limit_wheels(self, wheel: np.ndarray, reasons: set[str]) -> np.ndarray:
        peak = _peak_abs(wheel)
        if peak > self._w_max:
            wheel = wheel * (self._w_max / peak)
            if peak > self._w_max * _MATERIAL:
                reasons.add("wheel_speed")
        # the change's peak on floats (the array difference's values); the array when it is used
        prev = self._wheel_prev
        peak = _peak_abs_items([w - p for w, p in zip(wheel.tolist(), prev.tolist(), strict=True)])
        if peak > self._a_step:
            wheel = prev + (wheel - prev) * (self._a_step / peak)
            if peak > self._a_step * _MATERIAL:
                reasons.add("wheel_accel")
        return wheel

    def _log_episodes(self, t: float, reasons: AbstractSet[str], details: dict[str, str]) -> None:
        new = reasons - self._previous_reasons if reasons else reasons
        for reason in _ordered(new) if new else ():
            detail = details.get(reason, "")
            self.events.append(SafetyEvent(t_s=t, reason=reason, detail=detail))
            level = (
                logging.WARNING
                if reason in STOP_REASONS or reason in ("estimator_fault", "nonfinite_command")
                else logging.INFO
            )
            log.log(level, "safety: %s at t=%.2f s%s", reason, t, f": {detail}" if detail else "")
        self._previous_reasons = reasons  # the tick's own set, not changed after its decision


def _rot(tick: _Tick) -> np.ndarray:
    """The tick's world -> body rotation."""
    return tick.rot if tick.rot is not None else rotation_world_to_body(tick.theta)


def _finite(values: np.ndarray) -> bool:
    return all(map(math.isfinite, values.tolist()))


def _peak_abs(values: Any) -> float:
    """Largest |x| of a vector (0 if empty; NaN if any entry is not finite or unreadable)."""
    if type(values) is np.ndarray and values.dtype is FLOAT64:
        # the usual case, without the conversion
        items = values.tolist() if values.ndim == 1 else values.reshape(-1).tolist()
    else:
        try:
            items = np.asarray(values, dtype=float).reshape(-1).tolist()
        except (TypeError, ValueError):
            return math.nan
    return _peak_abs_items(items)


def _peak_abs_items(items: list[float]) -> float:
    """:func:`_peak_abs` of a list of floats."""
    if not items:
        return 0.0
    if not all(map(math.isfinite, items)):
        return math.nan
    return max(map(abs, items))


def _as_vec3(value: Any) -> np.ndarray | None:
    if type(value) is np.ndarray and value.dtype is FLOAT64 and value.shape == (3,):
        return value  # what the conversion below returns (a view of it)
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return arr if arr.shape == (3,) else None


def _ordered(reasons: Iterable[str]) -> tuple[str, ...]:
    if not reasons:
        return ()
    present = set(reasons)
    return tuple(r for r in REASONS if r in present)


_QUIET_REASONS: tuple[tuple[frozenset[str], tuple[str, ...]], ...] = tuple(
    (
        frozenset(r for i, r in enumerate(_QUIET) if mask >> i & 1),
        _ordered(r for i, r in enumerate(_QUIET) if mask >> i & 1),
    )
    for mask in range(1 << len(_QUIET))
)
"""Per bit mask of :data:`_QUIET`: the reasons as a set and in :data:`REASONS`' order."""


# ------------------------------------------------------------------ reading safety_state


def parse_state(state: str) -> tuple[str, tuple[str, ...]]:
    """Split a ``safety_state`` string into its mode and its reasons."""
    mode, _, rest = str(state).partition(":")
    return mode, tuple(r for r in rest.split("+") if r)


def stop_count(states: Iterable[str]) -> int:
    """Number of stop episodes (ticks entering mode ``stop``) in a ``safety_state`` column."""
    count, previous = 0, ""
    for state in states:
        mode = parse_state(state)[0]
        if mode == "stop" and previous != "stop":
            count += 1
        previous = mode
    return count


def intervention_count(states: Iterable[str]) -> int:
    """Number of intervention episodes: per reason, the ticks where it becomes active.

    ``startup`` (reduced speed at the start, part of every run) is not counted.
    """
    count = 0
    previous: set[str] = set()
    for state in states:
        reasons = set(parse_state(state)[1]) - _NOT_COUNTED
        count += len(reasons - previous)
        previous = reasons
    return count
