"""Following a leading partner: a passive interaction port and a phase that follows the partner.

Two pieces, both between the intent chain and the base, both shared by every corrector:

- :class:`PassivityController` -- the time-domain passivity observer/controller of Hannaford &
  Ryu (IEEE T-RO 2002; Ryu, Kwon & Hannaford, IEEE T-RO 2004) at the handle. The observer sums
  the energy the person has put into the robot through the handle, ``E = sum F . v dt`` (the
  estimated handle force, world frame, and the commanded base velocity; the twist channel
  likewise with torque and yaw rate). Whenever a command would take ``E`` below ``-E0`` (the
  robot giving the person more than the reserve ``E0`` it may spend), the controller adds the
  smallest velocity *along the force* that keeps ``E = -E0``: an extra admittance that yields to
  the person exactly as much as the energy balance needs. So by construction the port never
  gives more than ``E0`` whatever the corrector (paper or MPC), the music or the partner does:
  stiff or soft, early or late. It needs no model of the partner.
- :class:`PhaseFollower` -- a phase variable (a time scaling of the music-timed reference, as in
  phase-based human-robot dance of Kosuge et al. and in Hirata's ballroom dance robots): the
  reference is read at phase time ``s`` instead of music time ``t``, with
  ``ds/dt = 1 + r``, ``r = r_max * clip(F_t / F_lead, -1, 1)`` where ``F_t`` is the accepted force
  along the reference's direction of travel. A partner who pulls along the path (ahead of the
  music) speeds the reference up, one who holds back slows it down; released, the phase returns to
  the music at ``r_max`` (``|s - t|`` is bounded by ``lead_max_s``). The paper's push and pull
  still produce the corrector's offset and its decay; the phase only moves the reference in time.

Frames: world frame (REP-103) for forces and velocities; body frame nowhere here. Units: N, m/s,
N m, rad/s, J, s.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dancempc.floats import parabolic_peak

__all__ = [
    "HAND_STIFFNESS_MIN_N_PER_M",
    "BrakingStiffness",
    "FigureFit",
    "FigurePhase",
    "ForceErrorBound",
    "ImpedanceEstimate",
    "ImpedanceEstimator",
    "PassivityController",
    "PassivityStep",
    "PartnerPhase",
    "PhaseFollower",
    "StartupGuard",
    "StiffnessEstimator",
    "compliant_stop",
    "sure_deceleration_mps2",
    "wheel_guard",
    "yield_to_force",
]


@dataclass(frozen=True)
class PassivityStep:
    """One tick of the passivity controller."""

    cmd_world: np.ndarray
    """The command after the controller: (vx [m/s], vy [m/s], omega [rad/s]), world frame."""
    energy_j: float
    """The observed port energy after this tick [J] (>= -reserve by construction)."""
    added_admittance: float
    """The added velocity per unit force of this tick [m/(N s)] (0: the command was passive)."""


HAND_STIFFNESS_MIN_N_PER_M = 30.0
"""The least stiffness the partner's hand ``p + F / K`` is worked out with [N/m] (a soft or
not yet estimated partner would put it far away): the MPC's hand objective
(:meth:`ImpedanceEstimator.partner_hand`) and the motion phase's hand (the controller)."""


class PassivityController:
    """Time-domain passivity observer/controller at the handle (Hannaford & Ryu 2002).

    Parameters
    ----------
    reserve_j
        ``E0``: the energy [J] the robot may give the person over the whole run (>= 0).
    torque_arm_m
        Converts the twist channel: torque [N m] and yaw rate [rad/s] enter the energy as the
        product ``tau omega``; the yielding velocity for the twist is ``beta * tau / arm^2`` so
        that one admittance ``beta`` [m/(N s)] is used for both channels.

    Since ``E >= -E0`` holds before every tick, the deficit of a tick is at most the energy the
    command itself would give away, so the added velocity is at most the command's component
    against the force: the controller projects the command onto ``F . v >= 0`` once the reserve
    is spent, never more. No model of the partner, no tuning beyond ``E0``.
    """

    def __init__(
        self,
        reserve_j: float,
        torque_arm_m: float = 0.25,
        split: bool = False,
        force_uncertainty_n: float = 0.0,
        storage_max_j: float = math.inf,
        yield_max_mps: float = 0.5,
        brake_decel_mps2: float = math.inf,
        brake_lag_s: float = 0.0,
        brake_force_max_n: float = math.inf,
        credit_sure: bool = False,
        torque_uncertainty_nm: float | None = None,
    ) -> None:
        if not reserve_j >= 0.0 or not math.isfinite(reserve_j):
            raise ValueError(f"reserve_j must be a finite energy >= 0 [J], got {reserve_j!r}")
        if not torque_arm_m > 0.0:
            raise ValueError(f"torque_arm_m must be > 0 [m], got {torque_arm_m!r}")
        if not force_uncertainty_n >= 0.0 or not math.isfinite(force_uncertainty_n):
            raise ValueError(
                f"force_uncertainty_n must be a finite force >= 0 [N], got {force_uncertainty_n!r}"
            )
        self.reserve_j = float(reserve_j)
        self.torque_arm_m = float(torque_arm_m)
        self.split = bool(split)
        """Two ports, planar (F . v) and twist (tau omega), each with half the reserve: the
        energy an (estimated) torque brings in never pays for the planar port, and back."""
        if not storage_max_j >= 0.0:
            raise ValueError(f"storage_max_j must be >= 0 [J], got {storage_max_j!r}")
        self.storage_max_j = float(storage_max_j)
        """The most each port of :meth:`observe` keeps of what the person put in [J] (an energy
        tank's upper bound): energy spent against the person at any moment is at most this plus
        the port's reserve, so a stiff hold ``K`` sees at most ``sqrt(2 K (cap + E0 / 2))`` of
        extra force from it."""
        if not brake_decel_mps2 > 0.0 or not brake_lag_s >= 0.0:
            raise ValueError(
                f"brake_decel_mps2 must be > 0 [m/s^2] and brake_lag_s >= 0 [s], got "
                f"{brake_decel_mps2!r}, {brake_lag_s!r}"
            )
        self.brake_decel_mps2 = float(brake_decel_mps2)
        """The deceleration the base is sure to reach [m/s^2] (inf: no braking reserve)."""
        self.brake_lag_s = float(brake_lag_s)
        """The time before braking starts [s] (the motors' lag and one control period)."""
        if not brake_force_max_n > 0.0:
            raise ValueError(f"brake_force_max_n must be > 0 [N], got {brake_force_max_n!r}")
        self.brake_force_max_n = float(brake_force_max_n)
        """The largest force the person can put on the handle [N] (inf: unknown). Finite, the
        braking reserve is ``(F_max + dF_t + dF) d`` whatever the stiffness (the force errors
        the observer counts a flow out with): passive with any partner whose
        force stays below it."""
        self.credit_sure = bool(credit_sure)
        """:meth:`observe` credits the planar port only with what is sure under the controller's
        force-error bound (:meth:`set_force_error`): ``max(0, F . v - dF_t |v|)`` where the
        nominal lower bound ``F . v - dF |v|`` is positive; flows out are counted at ``dF``."""
        self.yield_max_mps = float(yield_max_mps)
        """The largest planar yield :meth:`limit` adds along the force [m/s]; beyond it the
        command is slowed down instead."""
        self.force_uncertainty_n = float(force_uncertainty_n)
        """``dF``: the bound of the force estimate's error [N] of :meth:`observe` and
        :meth:`limit` (the torque's is ``dF * torque_arm_m`` unless ``torque_uncertainty_nm``
        says it); :meth:`set_force_error` may raise it tick by tick (never below this)."""
        if torque_uncertainty_nm is not None and not (
            torque_uncertainty_nm >= 0.0 and math.isfinite(torque_uncertainty_nm)
        ):
            raise ValueError(
                f"torque_uncertainty_nm must be None or a finite torque >= 0 [N m], got "
                f"{torque_uncertainty_nm!r}"
            )
        self.torque_uncertainty_nm = (
            None if torque_uncertainty_nm is None else float(torque_uncertainty_nm)
        )
        """``dtau``: the twist port's bound of the torque estimate's error [N m], in
        :meth:`observe` and :meth:`limit` alike (None: ``dF * torque_arm_m`` with the planar
        port's ``dF`` of each). The twist port is credited only by a torque, so with ``dtau > 0``
        and no torque every radian the robot turns costs ``dtau`` joules: its whole run may turn
        ``E0 / (2 dtau)`` radians (0.33 rad at 3 N x 0.25 m), and a routine with turns stops
        turning once the port is spent."""
        self.reset()

    def set_force_error(self, bound_n: float) -> None:
        """The force estimate's error bound [N] :meth:`limit` assumes from now on.

        At least ``force_uncertainty_n`` (a smaller or non-finite value means that). It widens
        what :meth:`limit` must be sure of: the power's lower bound ``F . v - dF |v|`` of the
        next command, whether a force is clear enough to yield along (``|F| >= 2 dF``) and the
        force against the motion while braking (``f0``). The observer (:meth:`observe`) keeps
        ``force_uncertainty_n``: counting every metre at an error of 10-40 N (what a stiff
        partner's realised errors are) left no energy to follow with.
        """
        base = self.force_uncertainty_n
        self._df_limit = max(base, bound_n) if math.isfinite(bound_n) else base

    def reset(self) -> None:
        """No energy exchanged yet."""
        self._energy_j = 0.0
        self._planar_j = 0.0
        self._twist_j = 0.0
        self._df_limit = self.force_uncertainty_n

    @property
    def channel_energies_j(self) -> tuple[float, float]:
        """(planar, twist) observed energies [J] (split only; else both 0)."""
        return self._planar_j, self._twist_j

    @property
    def energy_j(self) -> float:
        """Observed energy the person has put in so far [J]."""
        return self._energy_j

    def step(self, force_world: np.ndarray, cmd_world: np.ndarray, dt_s: float) -> PassivityStep:
        """Observe one tick and, if needed, add the yielding velocity that keeps ``E >= -E0``.

        Parameters
        ----------
        force_world
            Estimated handle force and torque (fx [N], fy [N], tz [N m]), world frame.
        cmd_world
            The corrector's command (vx [m/s], vy [m/s], omega [rad/s]), world frame.
        dt_s
            Control period [s].
        """
        f = np.asarray(force_world, dtype=float)
        v = np.asarray(cmd_world, dtype=float)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(v))):
            # No trustworthy force or command: pass the command on (the supervisor brakes on
            # non-finite commands); the observer does not count the tick.
            return PassivityStep(v.copy(), self._energy_j, 0.0)
        arm2 = self.torque_arm_m**2
        if self.split:
            return self._step_split(f, v, dt_s, arm2)
        power = f[0] * v[0] + f[1] * v[1] + f[2] * v[2]
        after = self._energy_j + power * dt_s
        beta = 0.0
        if after < -self.reserve_j:
            # Yield along the force: v' = v + beta (fx, fy, tz / arm^2); the energy grows by
            # beta (fx^2 + fy^2 + tz^2 / arm^2) dt >= 0.
            gain = f[0] ** 2 + f[1] ** 2 + f[2] ** 2 / arm2
            if gain > 0.0:
                beta = (-self.reserve_j - after) / (gain * dt_s)
                v = v + beta * np.array([f[0], f[1], f[2] / arm2])
                after = after + beta * gain * dt_s
        self._energy_j = after
        return PassivityStep(v, after, beta)

    # ------------------------------------------------------------ robust, measured flow
    def _lower_power(self, f: np.ndarray, v: np.ndarray, d_f: float) -> tuple[float, float]:
        """(planar, twist) lower bounds of the true power [W] for a force error within ``dF``.

        ``F_true . v >= F . v - dF |v|`` for any ``|F_true - F| <= dF`` (Cauchy-Schwarz).
        """
        planar = f[0] * v[0] + f[1] * v[1] - d_f * math.hypot(v[0], v[1])
        twist = f[2] * v[2] - self._torque_error(d_f) * abs(v[2])
        return planar, twist

    def _torque_error(self, d_f: float) -> float:
        """The twist port's torque error bound [N m] beside the planar force bound ``d_f``."""
        d_tau = self.torque_uncertainty_nm
        return d_f * self.torque_arm_m if d_tau is None else d_tau

    def observe(self, force_world: np.ndarray, velocity_world: np.ndarray, dt_s: float) -> float:
        """Count one tick of the *measured* port flow; return the observed energy [J].

        ``E += (F . v - dF |v|) dt`` per port (planar, twist; each keeps half the reserve) with the
        base's measured velocity ``velocity_world`` (the handle moves with the base): a lower bound
        of the energy the person really put in whenever the force estimate is within ``dF`` of the
        true force, whatever the supervisor, the wheels or the motors did to the command. A
        non-finite tick is not counted. ``dF`` is ``force_uncertainty_n`` here, whatever
        :meth:`set_force_error` says (see there), except for what the planar port is credited
        with ``credit_sure``: a positive planar flow counts only ``max(0, F . v - dF_t |v|)``
        with ``dF_t`` the bound :meth:`set_force_error` set, the energy the person put in
        for every force within ``dF_t`` of the estimate. The tank then never holds energy that
        an estimate the controller knows to be off by ``dF_t`` made up.
        """
        f = np.asarray(force_world, dtype=float)
        v = np.asarray(velocity_world, dtype=float)
        if np.all(np.isfinite(f)) and np.all(np.isfinite(v)):
            planar, twist = self._lower_power(f, v, self.force_uncertainty_n)
            if self.credit_sure and planar > 0.0:  # the same bound at dF_t (>= dF)
                planar = max(self._lower_power(f, v, self._df_limit)[0], 0.0)
            cap = self.storage_max_j
            self._planar_j = min(self._planar_j + planar * dt_s, cap)
            self._twist_j = min(self._twist_j + twist * dt_s, cap)
            self._energy_j = self._planar_j + self._twist_j
        return self._energy_j

    def braking_energy_j(
        self,
        force_world: np.ndarray,
        velocity_world: np.ndarray,
        stiffness_n_per_m: float,
        damping_ns_per_m: float = 0.0,
    ) -> float:
        """A bound of the energy the robot gives the person while it brakes from ``velocity`` [J].

        Stopping from speed ``s`` takes the distance ``d = s (lag) + s^2 / (2 a)`` (``a`` =
        ``brake_decel_mps2``, ``lag`` = ``brake_lag_s``). Over it the person's force against the
        motion starts at ``f0 = -F . v / s + dF`` (negative while they pull along) and grows by
        ``K x`` after ``x`` if their hand stops dead (``K`` = ``stiffness_n_per_m``), and their
        damping ``D`` (``damping_ns_per_m``) meets the robot's velocity ``u(t)`` with ``D u``:
        ``B = int_0^d max(0, f0 + K x) dx + D int u^2 dt`` with
        ``int u^2 dt = s^2 lag + s^3 / (3 a)`` (``s`` for the lag, then ``s - a t`` for
        ``s / a``; ``max(0, x + y) <= max(0, x) + y`` for ``y >= 0``, so the sum bounds the
        work of the force ``f0 + K x + D u``). 0 without a deceleration bound. With a bound of
        the person's force (``brake_force_max_n``) ``B = (F_max + dF_t + dF) d``, in the
        observer's currency (the estimate is off by up to ``dF_t``, the limit's bound, and
        :meth:`observe` counts a flow out at ``dF`` more): the force against the motion
        never exceeds ``F_max`` and, for a stiffness without bound, reaches it at once, so this
        is the least bound that holds for every stiffness and damping (``stiffness_n_per_m``
        and the force now are not used). A stiffness or damping that is not a number bounds
        nothing and counts as unbounded (``inf`` for any motion).
        """
        if not math.isfinite(self.brake_decel_mps2):
            return 0.0
        f = np.asarray(force_world, dtype=float)
        v = np.asarray(velocity_world, dtype=float)
        return self._braking(
            float(f[0]),
            float(f[1]),
            float(v[0]),
            float(v[1]),
            max(float(stiffness_n_per_m), 0.0) if not math.isnan(stiffness_n_per_m) else math.inf,
            self._df_limit,
            max(float(damping_ns_per_m), 0.0) if not math.isnan(damping_ns_per_m) else math.inf,
        )

    def _braking(
        self, fx: float, fy: float, vx: float, vy: float, k: float, d_f: float, b: float = 0.0
    ) -> float:
        """:meth:`braking_energy_j` on Python floats (``k, b >= 0``; a finite deceleration)."""
        s = math.hypot(vx, vy)
        if s == 0.0:
            return 0.0
        lag, a = self.brake_lag_s, self.brake_decel_mps2
        d = s * lag + s * s / (2.0 * a)
        if self.brake_force_max_n < math.inf:
            # any stiffness: the whole force at once, in the observer's currency: the estimate
            # is off by up to dF (d_f) and the observer counts a flow out at dF more
            # (force_uncertainty_n), so it counts at most (F_max + d_f + dF) per metre
            return (self.brake_force_max_n + d_f + self.force_uncertainty_n) * d
        # the damping's work against the braking base: D int u^2 dt
        damped = b * s * s * (lag + s / (3.0 * a)) if b > 0.0 else 0.0
        f0 = -(fx * vx + fy * vy) / s + d_f  # < 0: a pull along
        if k < 1e-9:  # no stiffness (and no overflow of f0 / k)
            return max(f0, 0.0) * d + damped
        x0 = min(max(-f0 / k, 0.0), d)  # where the force turns against the motion
        return f0 * (d - x0) + 0.5 * k * (d * d - x0 * x0) + damped

    def limit(
        self,
        force_world: np.ndarray,
        cmd_world: np.ndarray,
        dt_s: float,
        stiffness_n_per_m: float = 0.0,
        damping_ns_per_m: float = 0.0,
    ) -> PassivityStep:
        """The command that keeps the observed energy of the next tick >= the floor (robust).

        Per port (floor ``-E0 / 2``), for the lower bound ``g(v) = F . v - dF |v|`` of the power:
        a command with ``E + g(v) dt >= floor`` passes unchanged. Otherwise, if the force is
        clearly there (``|F| >= 2 dF``) and ``beta = need / (|F| - dF) <= yield_max_mps``, the
        robot yields: ``v + beta F / |F|`` (``g`` grows by at least ``beta (|F| - dF)``); else the
        command is scaled down, ``alpha v`` with ``alpha g(v) dt = floor - E`` (``g`` is
        positively homogeneous), down to standing still, and what is still short (only after a
        measured deficit) is yielded along a clear force, at most ``yield_max_mps``. Standing
        still never takes energy, so the floor holds as far as the base does what it is told;
        the measured flow of :meth:`observe` counts what it really did. Nothing is committed.

        With a deceleration bound (``brake_decel_mps2``) the planar command is then scaled down
        until the port could still brake from it, ``E + g(v) dt - B(v) >= floor``
        (:meth:`braking_energy_j` with ``stiffness_n_per_m`` and ``damping_ns_per_m``;
        ``alpha = 0`` always does while ``E >= floor``): a partner
        who stops or turns back against the robot's momentum finds the energy of the braking
        already in the tank.
        """
        f = np.asarray(force_world, dtype=float)
        v = np.asarray(cmd_world, dtype=float).copy()
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(v))):
            return PassivityStep(v, self._energy_j, 0.0)
        floor = -0.5 * self.reserve_j
        d_f = self._df_limit
        planar, twist = self._lower_power(f, v, d_f)
        beta_out = 0.0
        need = (floor - self._planar_j) / dt_s - planar  # [W] short of the floor
        if need > 0.0:
            mag = math.hypot(f[0], f[1])
            clear = mag >= 2.0 * d_f and mag > 0.0
            beta = need / (mag - d_f) if clear else math.inf
            room = (floor - self._planar_j) / dt_s  # <= 0 while E >= floor
            if beta > self.yield_max_mps:
                # no small yield does it: slow down (standing still always does while E >=
                # floor); what is still short (a measured deficit) is yielded, bounded
                if planar < 0.0:
                    alpha = min(max(room / planar, 0.0), 1.0)
                    v[:2] *= alpha
                    planar *= alpha
                short = room - planar
                beta = min(short / (mag - d_f), self.yield_max_mps) if clear and short > 0 else 0.0
            if beta > 0.0:
                v[:2] += beta * f[:2] / mag
                beta_out = beta / mag
        need_t = (floor - self._twist_j) / dt_s - twist
        if need_t > 0.0:
            d_tau = self._torque_error(d_f)
            if abs(f[2]) >= 2.0 * d_tau and f[2] != 0.0:
                v[2] += math.copysign(need_t / (abs(f[2]) - d_tau), f[2])
            else:
                room = (floor - self._twist_j) / dt_s
                v[2] *= min(max(room / twist, 0.0), 1.0) if twist < 0.0 else 0.0
        if math.isfinite(self.brake_decel_mps2):
            # after a measured deficit (E < floor) the command must not lower the worst case
            # after braking below where standing still leaves it (E): a yield whose braking
            # costs more than it brings in would otherwise pump energy into a damped partner
            # tick after tick (issue 19: -2.2 J against a 0.5 J reserve)
            floor_b = min(floor, self._planar_j)
            # on Python floats (up to 31 evaluations in a tick): the same operations as
            # _lower_power and braking_energy_j on (alpha vx, alpha vy), without an array each
            fx, fy, vx, vy = float(f[0]), float(f[1]), float(v[0]), float(v[1])
            # a stiffness or damping that is not a number bounds nothing: unbounded (inf), so
            # only standing still keeps the reserve (conservative, not optimistic)
            k, b = float(stiffness_n_per_m), float(damping_ns_per_m)
            k = math.inf if math.isnan(k) else max(k, 0.0)
            b = math.inf if math.isnan(b) else max(b, 0.0)

            def slack(alpha: float) -> float:
                ux, uy = alpha * vx, alpha * vy
                power = fx * ux + fy * uy - d_f * math.hypot(ux, uy)
                brake = self._braking(fx, fy, ux, uy, k, d_f, b)
                return self._planar_j + power * dt_s - brake - floor_b

            if slack(1.0) < 0.0:
                lo, hi = 0.0, 1.0  # slack(lo) >= 0 > slack(hi)
                for _ in range(30):
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if slack(mid) >= 0.0 else (lo, mid)
                v[:2] *= lo
        return PassivityStep(v, self._energy_j, beta_out)

    def _step_split(self, f: np.ndarray, v: np.ndarray, dt_s: float, arm2: float) -> PassivityStep:
        """Each port keeps its own energy >= -E0 / 2 (planar along the force, twist the torque)."""
        floor = -0.5 * self.reserve_j
        v = v.copy()
        planar = self._planar_j + (f[0] * v[0] + f[1] * v[1]) * dt_s
        beta_p = 0.0
        gain = f[0] ** 2 + f[1] ** 2
        if planar < floor and gain > 0.0:
            beta_p = (floor - planar) / (gain * dt_s)
            v[:2] += beta_p * f[:2]
            planar = floor
        twist = self._twist_j + f[2] * v[2] * dt_s
        beta_t = 0.0
        gain_t = f[2] ** 2 / arm2
        if twist < floor and gain_t > 0.0:
            beta_t = (floor - twist) / (gain_t * dt_s)
            v[2] += beta_t * f[2] / arm2
            twist = floor
        self._planar_j, self._twist_j = planar, twist
        self._energy_j = planar + twist
        return PassivityStep(v, self._energy_j, max(beta_p, beta_t))


class ForceErrorBound:
    """An online bound of the force-now estimate's error, from its realised residuals [N].

    The force estimate now (:meth:`ImpedanceEstimator.force_now`) predicts the handle force over
    the sensor's lag ``delay_s``; the spring-law force measured ``delay_s`` later is that force
    as the sensor saw it. Their difference, the *realised residual* ``r``, is the prediction's
    actual error (up to the lag model's). The bound is ``max(floor_n, gain * max r)`` over the
    last ``window_s``: it grows as soon as a stiff partner, a fast reversal or the dead-band
    makes the estimate wrong, and decays back to ``floor_n`` a window after it is right again.
    A fixed ``dF`` (the earlier design's 3 N) was exceeded in 65-97 % of the ticks of every
    partner scenario.
    """

    def __init__(self, delay_s: float, dt_s: float, window_s: float, gain: float, floor_n: float):
        if not dt_s > 0.0 or not delay_s >= 0.0 or not window_s > 0.0:
            raise ValueError(
                f"need dt_s > 0, delay_s >= 0 and window_s > 0 [s], got {dt_s!r}, {delay_s!r}, "
                f"{window_s!r}"
            )
        if not gain > 0.0 or not floor_n >= 0.0:
            raise ValueError(f"need gain > 0 and floor_n >= 0 [N], got {gain!r}, {floor_n!r}")
        self.delay_ticks = max(int(round(delay_s / dt_s)), 1)
        self.window_ticks = max(int(round(window_s / dt_s)), 1)
        self.gain = float(gain)
        self.floor_n = float(floor_n)
        self.reset()

    def reset(self) -> None:
        """No residual seen yet."""
        self._pred: collections.deque[np.ndarray | None] = collections.deque()
        self._peak: collections.deque[tuple[int, float]] = collections.deque()  # decreasing
        self._tick = 0
        self._bound = self.floor_n

    @property
    def bound_n(self) -> float:
        """The current bound [N]."""
        return self._bound

    def step(self, measured_world: np.ndarray, predicted_world: np.ndarray | None) -> float:
        """Add one tick; return the bound for this tick's estimate [N].

        ``measured_world``: the spring-law force the estimator read this tick (its sample of the
        force ``delay_s`` ago), (fx, fy) world [N]; ``predicted_world``: the force-now estimate of
        this tick (None: none yet). Non-finite values are skipped.
        """
        m = np.asarray(measured_world, dtype=float)[:2]
        self._pred.append(None if predicted_world is None else np.array(predicted_world[:2]))
        tick = self._tick
        self._tick += 1
        if len(self._pred) > self.delay_ticks:
            old = self._pred.popleft()
            if old is not None and np.all(np.isfinite(old)) and np.all(np.isfinite(m)):
                r = math.hypot(float(m[0] - old[0]), float(m[1] - old[1]))
                while self._peak and self._peak[-1][1] <= r:
                    self._peak.pop()
                self._peak.append((tick, r))
        while self._peak and self._peak[0][0] <= tick - self.window_ticks:
            self._peak.popleft()
        peak = self._peak[0][1] if self._peak else 0.0
        self._bound = max(self.floor_n, self.gain * peak)
        return self._bound


class BrakingStiffness:
    """The partner stiffness the braking reserve assumes [N/m]: one that does not collapse.

    ``max(floor, K + n sigma, max of K over the last memory_s)`` with ``K`` and ``sigma`` the
    impedance estimate's stiffness and its standard deviation. A stiff, lightly damped partner
    who leads away while the robot follows makes the Kalman estimate of ``K`` collapse (the
    force grows while the robot moves toward it, which the filter explains by the partner's
    own motion): the braking reserve, computed with the collapsed value, then lets the robot
    run past the partner's hand. A partner's stiffness changes slowly (the estimate's forgetting
    is seconds), so the largest recent estimate and the estimate's upper confidence bound are
    what the braking energy is sure of.
    """

    def __init__(
        self,
        floor_n_per_m: float,
        sigmas: float,
        memory_s: float,
        dt_s: float,
        std_max_n_per_m: float = math.inf,
    ):
        if not (
            floor_n_per_m >= 0.0
            and sigmas >= 0.0
            and memory_s >= 0.0
            and dt_s > 0.0
            and std_max_n_per_m >= 0.0
        ):
            raise ValueError(
                f"need floor_n_per_m >= 0, sigmas >= 0, memory_s >= 0, dt_s > 0 and "
                f"std_max_n_per_m >= 0, got {floor_n_per_m!r}, {sigmas!r}, {memory_s!r}, "
                f"{dt_s!r}, {std_max_n_per_m!r}"
            )
        self.floor_n_per_m = float(floor_n_per_m)
        self.sigmas = float(sigmas)
        self.std_max_n_per_m = float(std_max_n_per_m)
        """The standard deviation counted at most [N/m]: the filter's bounded forgetting lets it
        grow to the estimate itself, which would double a stiff partner's braking stiffness."""
        self.window_ticks = int(round(memory_s / dt_s))
        self.reset()

    def reset(self) -> None:
        """No estimate seen yet."""
        self._peak: collections.deque[tuple[int, float]] = collections.deque()  # decreasing
        self._tick = 0

    def step(self, stiffness_n_per_m: float, std_n_per_m: float = 0.0) -> float:
        """Add this tick's estimate (``K``, its standard deviation); return the bound [N/m].

        A non-finite estimate or standard deviation is no bound: the result is ``inf`` (the
        braking reserve then holds the robot still), and the memory does not keep it.
        """
        if not (math.isfinite(stiffness_n_per_m) and math.isfinite(std_n_per_m)):
            self._tick += 1
            return math.inf
        k = max(float(stiffness_n_per_m), 0.0)
        sd = float(std_n_per_m)
        tick = self._tick
        self._tick += 1
        out = max(self.floor_n_per_m, k + self.sigmas * min(max(sd, 0.0), self.std_max_n_per_m))
        if self.window_ticks > 0:
            while self._peak and self._peak[-1][1] <= k:
                self._peak.pop()
            self._peak.append((tick, k))
            while self._peak[0][0] <= tick - self.window_ticks:
                self._peak.popleft()
            out = max(out, self._peak[0][1])
        return out


class PhaseFollower:
    """Phase time ``s`` of the music-timed reference, sped up or slowed by the partner's lead.

    Parameters
    ----------
    rate_max
        Largest relative change of the phase rate, ``|ds/dt - 1| <= rate_max`` [-].
    lead_force_n
        Accepted force along the direction of travel [N] that asks for ``rate_max``.
    lead_max_s
        Bound of ``|s - t|`` [s].
    min_speed_mps
        Below this reference speed [m/s] the direction of travel is undefined and the phase
        returns toward the music.
    """

    def __init__(
        self,
        rate_max: float = 0.3,
        lead_force_n: float = 15.0,
        lead_max_s: float = 1.0,
        min_speed_mps: float = 0.02,
    ) -> None:
        if not 0.0 <= rate_max < 1.0:
            raise ValueError(f"rate_max must be in [0, 1), got {rate_max!r}")
        if not lead_force_n > 0.0:
            raise ValueError(f"lead_force_n must be > 0 [N], got {lead_force_n!r}")
        if not lead_max_s >= 0.0:
            raise ValueError(f"lead_max_s must be >= 0 [s], got {lead_max_s!r}")
        self.rate_max = float(rate_max)
        self.lead_force_n = float(lead_force_n)
        self.lead_max_s = float(lead_max_s)
        self.min_speed_mps = float(min_speed_mps)
        self.reset()

    def reset(self, t0_s: float = 0.0) -> None:
        """Phase equal to music time ``t0_s``."""
        self._s = float(t0_s)

    @property
    def phase_s(self) -> float:
        """The phase time at which the reference is read [s]."""
        return self._s

    def step(
        self,
        t_s: float,
        force_world: np.ndarray,
        ref_velocity_world: np.ndarray,
        dt_s: float,
        active: bool,
    ) -> float:
        """Advance one tick; return the phase time for the next tick [s].

        Parameters
        ----------
        t_s
            Music time of this tick [s].
        force_world
            Accepted handle force (fx [N], fy [N], ...), world frame.
        ref_velocity_world
            The reference velocity at the current phase (vx [m/s], vy [m/s], ...).
        dt_s
            Control period [s].
        active
            Whether state judgement accepts a force on a planar axis.
        """
        v = np.asarray(ref_velocity_world, dtype=float)[:2]
        f = np.asarray(force_world, dtype=float)[:2]
        speed = float(np.hypot(*v))
        lead = self._s - t_s
        if active and speed >= self.min_speed_mps and np.all(np.isfinite(f)):
            along = float(f @ v) / speed
            rate = self.rate_max * max(-1.0, min(1.0, along / self.lead_force_n))
        else:
            # Back toward the music at most at rate_max, without overshooting it.
            rate = -math.copysign(min(self.rate_max, abs(lead) / dt_s), lead) if lead else 0.0
        s = self._s + (1.0 + rate) * dt_s
        t_next = t_s + dt_s
        s = min(max(s, t_next - self.lead_max_s), t_next + self.lead_max_s)
        self._s = max(s, 0.0)
        return self._s


class _LeadPhase:
    """What :class:`PartnerPhase` and :class:`FigurePhase` share: the phase and its lead.

    The phase moves toward ``t + lead`` at most ``rate_max`` away from the music's rate, within
    ``+-lead_max_s``.

    A subclass estimates the lead (:meth:`_take_lead`) and calls :meth:`_advance` once a tick.
    """

    def __init__(self, dt_s: float, rate_max: float, lead_max_s: float) -> None:
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0 [s], got {dt_s!r}")
        if not 0.0 <= rate_max < 1.0:
            raise ValueError(f"rate_max must be in [0, 1), got {rate_max!r}")
        if not lead_max_s >= 0.0:
            raise ValueError(f"lead_max_s must be >= 0 [s], got {lead_max_s!r}")
        self.dt_s = float(dt_s)
        self.rate_max = float(rate_max)
        self.lead_max_s = float(lead_max_s)
        self._n_lag = int(math.floor(lead_max_s / dt_s + 1e-9))
        self._s = 0.0
        self._lead = 0.0

    def _grid_times(self, duration_s: float, window_s: float) -> np.ndarray:
        """The reference's sample times [s], up to ``duration_s`` plus a lead and a window.

        Tick k of the grid is time (k - n_lag) dt: leads down to -lead_max_s before t = 0.
        """
        self._n_win = int(round(window_s / self.dt_s))
        n_ref = int(math.ceil(max(duration_s, 0.0) / self.dt_s)) + 2 * self._n_lag + self._n_win + 2
        return (np.arange(n_ref) - self._n_lag) * self.dt_s

    def _reset_phase(self, t0_s: float) -> None:
        self._s = float(t0_s)
        self._lead = 0.0

    @property
    def phase_s(self) -> float:
        """The phase time at which the reference is read [s]."""
        return self._s

    @property
    def lead_s(self) -> float:
        """The partner's estimated lead over the music [s] (> 0: ahead)."""
        return self._lead

    def _take_lead(self, lead_s: float) -> None:
        """A new lead estimate [s], bounded to ``+-lead_max_s``."""
        self._lead = min(max(lead_s, -self.lead_max_s), self.lead_max_s)

    def _advance(self, t_s: float) -> float:
        """The phase for the next tick after music time ``t_s`` [s]."""
        dt = self.dt_s
        t_next = t_s + dt
        # toward t + lead, at most rate_max away from the music's rate
        lo, hi = (1.0 - self.rate_max) * dt, (1.0 + self.rate_max) * dt
        step = min(max(t_next + self._lead - self._s, lo), hi)
        s = min(max(self._s + step, t_next - self.lead_max_s), t_next + self.lead_max_s)
        self._s = max(s, 0.0)
        return self._s


class PartnerPhase(_LeadPhase):
    """The partner's lead in time, from their motion: the phase converges to it (no integrator).

    :class:`PhaseFollower` integrates the force along the path, so its phase settles wherever
    that force averages zero: the partner's lead *plus* everything else that makes the robot
    lag them (its own tracking lag, a start-up hold, a larger figure), and a force transient is
    kept for good. With an MPC that tracks the partner's estimated hand the force hardly depends
    on the phase, and the phase drifts: on ``default`` it sat at its 1 s bound for a partner
    0.3 s ahead, and a partner 0.3 s *behind* the music got a phase 0.3-0.6 s *ahead*.

    Here the lead is estimated: the partner's velocity ``v_h`` over the last ``window_s`` is
    compared with the reference's at every lead ``L`` in ``+-lead_max_s`` (one tick apart),
    ``C(L) = sum_i v_h(t_i) . v_r(t_i + L) / sqrt(sum_i |v_r(t_i + L)|^2)``, and the lead is the
    peak (refined by a parabola). ``C`` is invariant under a rotation of the world and under a
    scale of the partner's velocity (a larger or smaller figure, an unknown stiffness), so a
    larger figure does not read as a lead. The partner's velocity is the difference over a tick
    of their estimated hand, ``p + F / K`` (centred half a tick back; the force now and the
    impedance estimate's stiffness: where the partner's spring would be at rest; its error
    ``(D / K) (v_h - v)`` is small while the robot follows). The phase
    moves toward ``t + L`` at most at ``rate_max``: ``|ds/dt - 1| <= rate_max``.

    Parameters
    ----------
    reference_velocity
        ``f(t) -> (n, >=2)`` the reference's velocity at the times ``t`` [m/s] (vectorised,
        e.g. :meth:`dancempc.reference.Reference.velocity`).
    duration_s
        The reference's duration [s]; it is sampled once on the tick grid up to
        ``duration_s + lead_max_s``.
    dt_s
        Control period [s].
    rate_max
        Largest ``|ds/dt - 1|`` [-].
    lead_max_s
        Bound of ``|s - t|`` and of the lead searched [s].
    window_s
        Length of the comparison [s].
    min_speed_mps
        The partner's RMS speed over the window [m/s] below which the lead is held (no motion,
        no timing).
    """

    def __init__(
        self,
        reference_velocity: Callable[[np.ndarray], np.ndarray],
        duration_s: float,
        dt_s: float,
        rate_max: float = 0.5,
        lead_max_s: float = 1.0,
        window_s: float = 2.0,
        min_speed_mps: float = 0.05,
    ) -> None:
        super().__init__(dt_s, rate_max, lead_max_s)
        if not window_s >= 2.0 * dt_s:
            raise ValueError(f"window_s must be >= 2 periods [s], got {window_s!r}")
        self.min_speed_mps = float(min_speed_mps)
        times = self._grid_times(duration_s, window_s)
        self._v_ref = np.asarray(reference_velocity(times), dtype=float)[:, :2]
        self._lags = np.arange(-self._n_lag, self._n_lag + 1)
        self._ahead = float(np.sum(self._v_ref[:, 0] ** 2 + self._v_ref[:, 1] ** 2))  # > 0 moves
        self.reset()

    def reset(self, t0_s: float = 0.0) -> None:
        """Phase equal to music time ``t0_s``, no history, lead 0."""
        self._reset_phase(t0_s)
        self._last: tuple[int, np.ndarray] | None = None
        self._v: collections.deque[tuple[int, float, float]] = collections.deque(maxlen=self._n_win)

    def estimate_lead(self) -> float | None:
        """The lead that best aligns the window's partner velocity with the reference's [s].

        None while the window holds fewer than two samples, the partner hardly moves or the
        reference does not move over the window.
        """
        if len(self._v) < 2:
            return None
        hist = np.array(self._v, dtype=float)
        ticks = hist[:, 0].astype(int)
        v_h = hist[:, 1:3]
        if float(np.sqrt(np.mean(np.sum(v_h * v_h, axis=1)))) < self.min_speed_mps:
            return None
        idx = ticks[:, None] + self._n_lag + self._lags[None, :]
        np.clip(idx, 0, len(self._v_ref) - 1, out=idx)
        v_r = self._v_ref[idx]  # (window, lags, 2)
        num = np.einsum("ij,ikj->k", v_h, v_r)
        den = np.sqrt(np.einsum("ikj,ikj->k", v_r, v_r))
        if not np.any(den > 1e-9):
            return None
        corr = np.where(den > 1e-9, num / np.maximum(den, 1e-12), -np.inf)
        j, shift = parabolic_peak(corr)  # the partner-lag metric's refinement
        # the difference over the tick before t_i is the hand's velocity at t_i - dt/2, compared
        # with the reference's at t_i + L: the peak sits half a tick short of the lead
        return float((self._lags[j] + shift + 0.5) * self.dt_s)

    def step(
        self,
        t_s: float,
        partner_position_world: np.ndarray | None,
    ) -> float:
        """Advance one tick; return the phase time for the next tick [s].

        Parameters
        ----------
        t_s
            Music time of this tick [s] (on the tick grid).
        partner_position_world
            The partner's estimated hand now (x [m], y [m]), world frame; None or non-finite: no
            sample this tick. Its velocity is the difference of consecutive ticks: inside the
            correlation a position noise only meets the reference's change over a tick.
        """
        dt = self.dt_s
        tick = int(round(t_s / dt))
        p = None if partner_position_world is None else np.asarray(partner_position_world)[:2]
        if p is not None and np.all(np.isfinite(p)):
            last = self._last
            if last is not None and last[0] == tick - 1:
                v = (p - last[1]) / dt
                self._v.append((tick, float(v[0]), float(v[1])))
            self._last = (tick, p.astype(float).copy())
        else:
            self._last = None
        lead = self.estimate_lead()
        if lead is not None:
            self._take_lead(lead)
        return self._advance(t_s)


@dataclass(frozen=True)
class FigureFit:
    """One fit of :class:`FigurePhase`: the partner's lead, impedance and figure scale."""

    lead_s: float
    """``L``: the partner's lead over the music [s] (> 0: ahead)."""
    stiffness_n_per_m: float
    """``K`` [N/m] (> 0)."""
    damping_ns_per_m: float
    """``D`` [N s/m] (>= 0)."""
    scale: float
    """``sigma``: the partner's figure over the music's [-]."""
    stiffness_std_n_per_m: float
    """Standard deviation of ``K`` from the fit's residual [N/m]."""
    damping_std_ns_per_m: float
    """Standard deviation of ``D`` [N s/m]."""
    offset_m: tuple[float, float] = (0.0, 0.0)
    """``b`` [m] (x, y, world): the partner's hand is ``sigma r(t + L) + b``."""
    window_s: float = 0.0
    """How much of the partner's motion the fit saw [s] (the window's first to last sample)."""


class FigurePhase(_LeadPhase):
    """The partner's lead in time, stiffness and damping, from the force on the known figure.

    The partner dances the music's figure at their own timing and size: their hand is
    ``p_h(t) = o + sigma (r(t + L) - o) + b`` (``r`` the reference's path, ``L`` their lead over
    the music, ``sigma`` the figure's scale about ``o``, ``b`` an offset), and they hold the
    handle through ``F = K (p_h - p) + D (v_h - v)``. Over the last ``window_s`` the measured
    force (``delay_s`` late, matched with the base's motion of ``delay_s`` before, as the
    impedance estimate does) is fitted, for every lead ``L`` in ``+-lead_max_s`` (one tick apart),
    by least squares in ``(K, D, sigma, b)``, and the lead is the one of the smallest residual
    (a parabola through it). The model is the figure, not a free drift: a drift as free as the
    partner's motion can explain any stiffness (a robot that moves with its partner gives no
    relative motion that a smooth drift could not absorb, so the Kalman estimate of
    :class:`ImpedanceEstimator` is biased by how the robot moves: toward 0 when it walks the
    figure in time, high when it runs ahead of a resisting partner), while the figure's shape
    fixes where the hand is once ``L`` and ``sigma`` are known. For each ``L`` the fit is: the
    offset ``b`` eliminated by centring over the window; ``sigma`` from the free linear fit
    ``F = A r + B v_r - K p - D v`` (``sigma = A / K``); then ``K``, ``D`` linear given
    ``sigma`` and ``sigma`` again given ``K``, ``D`` (two rounds), with a weak prior
    (``force_noise_n`` against one prior sigma ``K0``, ``D0``). Leads whose fit has ``K <= 0``
    are not physical and are skipped. The fit is invariant under a rigid motion of the world (the
    reference moves with it) and under a mirror; it runs every ``fit_every`` ticks.

    The phase moves toward ``t + L`` at most at ``rate_max`` (``|ds/dt - 1| <= rate_max``) and is
    held while the window holds no motion (the partner's force varies by less than
    ``min_force_n`` RMS, or the reference moves less than ``min_speed_mps`` RMS at every lead).

    Parameters
    ----------
    reference_position, reference_velocity
        ``f(t) -> (n, >=2)`` the reference's position [m] and velocity [m/s] at the times ``t``
        (vectorised); sampled once on the tick grid up to ``duration_s + lead_max_s``.
    duration_s, dt_s
        The reference's duration and the control period [s].
    delay_s
        The force's lag behind the base's motion [s] (``impedance_delay_s``).
    rate_max, lead_max_s, window_s
        Largest ``|ds/dt - 1|`` [-]; bound of ``|s - t|`` and of the lead searched [s]; length
        of the fit [s].
    prior_stiffness_n_per_m, prior_damping_ns_per_m, force_noise_n
        The weak prior: ``K0``, ``D0`` (also their standard deviations; None: the impedance
        estimate's, 150 N/m and 20 N s/m) and the force's error per axis and sample [N].
    fit_every
        Ticks between two fits (the lead is held in between).
    """

    def __init__(
        self,
        reference_position: Callable[[np.ndarray], np.ndarray],
        reference_velocity: Callable[[np.ndarray], np.ndarray],
        duration_s: float,
        dt_s: float,
        delay_s: float = 0.12,
        rate_max: float = 0.5,
        lead_max_s: float = 1.0,
        window_s: float = 2.0,
        prior_stiffness_n_per_m: float | None = None,
        prior_damping_ns_per_m: float | None = None,
        force_noise_n: float = 0.5,
        fit_every: int = 5,
        min_force_n: float = 0.5,
        min_speed_mps: float = 0.05,
    ) -> None:
        super().__init__(dt_s, rate_max, lead_max_s)
        if not window_s >= 4.0 * dt_s:
            raise ValueError(f"window_s must be >= 4 periods [s], got {window_s!r}")
        if not (delay_s >= 0.0 and math.isfinite(delay_s)):
            raise ValueError(f"delay_s must be a finite delay >= 0 [s], got {delay_s!r}")
        if prior_stiffness_n_per_m is None:
            prior_stiffness_n_per_m = ImpedanceEstimator.PRIOR_STIFFNESS_N_PER_M
        if prior_damping_ns_per_m is None:
            prior_damping_ns_per_m = ImpedanceEstimator.PRIOR_DAMPING_NS_PER_M
        if not (prior_stiffness_n_per_m > 0.0 and prior_damping_ns_per_m > 0.0):
            raise ValueError("the prior stiffness and damping must be > 0")
        if not force_noise_n > 0.0:
            raise ValueError(f"force_noise_n must be > 0 [N], got {force_noise_n!r}")
        if not (isinstance(fit_every, int) and fit_every >= 1):
            raise ValueError(f"fit_every must be an integer >= 1, got {fit_every!r}")
        self.fit_every = fit_every
        self.min_force_n = float(min_force_n)
        self.min_speed_mps = float(min_speed_mps)
        self.prior = np.array([prior_stiffness_n_per_m, prior_damping_ns_per_m], dtype=float)
        self._ridge = (force_noise_n / self.prior) ** 2
        self._n_delay = int(round(delay_s / dt_s))
        times = self._grid_times(duration_s, window_s)
        self._position = reference_position
        self._velocity = reference_velocity
        self._r_ref = np.asarray(reference_position(times), dtype=float)[:, :2].copy()
        self._v_ref = np.asarray(reference_velocity(times), dtype=float)[:, :2].copy()
        self._lags = np.arange(-self._n_lag, self._n_lag + 1)
        self.reset()

    def reset(self, t0_s: float = 0.0) -> None:
        """Phase equal to music time ``t0_s``, no history, lead 0, the prior impedance."""
        self._reset_phase(t0_s)
        self._fit: FigureFit | None = None
        self._motion: collections.deque[tuple[int, np.ndarray, np.ndarray]] = collections.deque(
            maxlen=self._n_delay + 1
        )
        # (music tick of the motion, force, position, velocity): one row per matched sample
        self._rows: collections.deque[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = (
            collections.deque(maxlen=self._n_win)
        )

    @property
    def last_fit(self) -> FigureFit | None:
        """The last fit (its lead unbounded); None before one."""
        return self._fit

    def fit(self) -> FigureFit | None:
        """The window's best fit; None without motion in it (or before 4 samples)."""
        n_rows = len(self._rows)
        if n_rows < 4:
            return None
        ticks = np.fromiter((r[0] for r in self._rows), dtype=int, count=n_rows)
        f = np.array([r[1] for r in self._rows])
        p = np.array([r[2] for r in self._rows])
        v = np.array([r[3] for r in self._rows])
        f_mean, p_mean, v_mean = f.mean(axis=0), p.mean(axis=0), v.mean(axis=0)
        f -= f_mean
        ff = float(np.sum(f * f))
        if ff < n_rows * self.min_force_n**2:
            return None
        p -= p.mean(axis=0)
        v -= v.mean(axis=0)
        # the window's ticks are consecutive: row i at lead j reads grid tick ticks[0] + i + j
        n_l = len(self._lags)
        seg = np.clip(ticks[0] + np.arange(n_rows + n_l - 1), 0, len(self._r_ref) - 1)
        r, vr = self._r_ref[seg], self._v_ref[seg]

        def sliding(x: np.ndarray) -> np.ndarray:
            """Sums of ``x`` (rows) over the window at every lead."""
            c = np.concatenate([np.zeros((1, *x.shape[1:])), np.cumsum(x, axis=0)])
            out: np.ndarray = c[n_rows:] - c[:-n_rows]
            return out

        def corr(a: np.ndarray, x: np.ndarray) -> np.ndarray:
            """``sum_i a[i + j] . x[i]`` at every lead ``j``."""
            out: np.ndarray = np.correlate(a[:, 0], x[:, 0], "valid") + np.correlate(
                a[:, 1], x[:, 1], "valid"
            )
            return out

        r_sum, vr_sum = sliding(r), sliding(vr)  # (lags, 2)
        vv_raw = sliding(np.einsum("ij,ij->i", vr, vr))
        moving = vv_raw >= n_rows * self.min_speed_mps**2
        if not np.any(moving):
            return None
        # every sum is over the window, per lead; r and v_r centred over the window
        rr = sliding(np.einsum("ij,ij->i", r, r)) - np.einsum("jk,jk->j", r_sum, r_sum) / n_rows
        rw = sliding(np.einsum("ij,ij->i", r, vr)) - np.einsum("jk,jk->j", r_sum, vr_sum) / n_rows
        ww = vv_raw - np.einsum("jk,jk->j", vr_sum, vr_sum) / n_rows
        # the centred p, v, f sum to zero: r's and v_r's means drop out of their products
        rp, rv, rf = (corr(r, x) for x in (p, v, f))
        wp, wv, wf = (corr(vr, x) for x in (p, v, f))
        pp, pv, vv = float(np.sum(p * p)), float(np.sum(p * v)), float(np.sum(v * v))
        pf, vf = float(np.sum(p * f)), float(np.sum(v * f))
        k0, d0 = self.prior
        lk, ld = self._ridge
        # the free fit F = A r + B v_r - K p - D v (weak prior on all four): sigma = A / K
        gram = np.empty((n_l, 4, 4))
        gram[:, 0, 0], gram[:, 0, 1], gram[:, 1, 1] = rr + lk, rw, ww + ld
        gram[:, 0, 2], gram[:, 0, 3], gram[:, 1, 2], gram[:, 1, 3] = -rp, -rv, -wp, -wv
        gram[:, 2, 2], gram[:, 2, 3], gram[:, 3, 3] = pp + lk, pv, vv + ld
        for i, j in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)):
            gram[:, j, i] = gram[:, i, j]
        rhs = np.empty((n_l, 4))
        rhs[:, 0], rhs[:, 1] = rf + lk * k0, wf + ld * d0
        rhs[:, 2], rhs[:, 3] = -pf + lk * k0, -vf + ld * d0
        theta = np.linalg.solve(gram, rhs[..., None])[..., 0]
        sigma = theta[:, 0] / np.where(np.abs(theta[:, 2]) > 1e-9, theta[:, 2], 1e-9)
        sigma = np.clip(sigma, 0.2, 5.0)
        for _ in range(2):
            # K, D given sigma: F = K (sigma r - p) + D (sigma v_r - v)
            x11 = sigma * sigma * rr - 2.0 * sigma * rp + pp
            x12 = sigma * sigma * rw - sigma * (rv + wp) + pv
            x22 = sigma * sigma * ww - 2.0 * sigma * wv + vv
            x1f, x2f = sigma * rf - pf, sigma * wf - vf
            a11, a22 = x11 + lk, x22 + ld
            b1, b2 = x1f + lk * k0, x2f + ld * d0
            det = a11 * a22 - x12 * x12
            k = (a22 * b1 - x12 * b2) / det
            d = (a11 * b2 - x12 * b1) / det
            # sigma given K, D: F + K p + D v = sigma (K r + D v_r)
            yz = k * rf + d * wf + k * k * rp + k * d * (rv + wp) + d * d * wv
            yy = k * k * rr + 2.0 * k * d * rw + d * d * ww
            sigma = np.clip(yz / np.maximum(yy, 1e-12), 0.2, 5.0)
        x11 = sigma * sigma * rr - 2.0 * sigma * rp + pp
        x12 = sigma * sigma * rw - sigma * (rv + wp) + pv
        x22 = sigma * sigma * ww - 2.0 * sigma * wv + vv
        x1f, x2f = sigma * rf - pf, sigma * wf - vf
        cost = (
            ff - 2.0 * (k * x1f + d * x2f) + k * k * x11 + 2.0 * k * d * x12 + d * d * x22
            + lk * (k - k0) ** 2 + ld * (d - d0) ** 2
        )  # fmt: skip
        cost = np.where(moving & (k > 0.0) & np.isfinite(cost), cost, np.inf)
        if not np.any(np.isfinite(cost)):
            return None
        j, shift = parabolic_peak(-cost)
        # the standard deviations of K and D at the lead: the residual's variance times the
        # inverse of the (K, D) normal matrix (sigma held)
        # residuals correlated over ticks (AR(1), lag-one correlation rho) count as
        # n (1 - rho) / (1 + rho) independent samples
        s2 = float(cost[j]) / max(2 * n_rows - 4, 1)
        sj_ = float(sigma[j])
        e = f - float(k[j]) * (sj_ * (r[j : j + n_rows] - r_sum[j] / n_rows) - p)
        e -= float(d[j]) * (sj_ * (vr[j : j + n_rows] - vr_sum[j] / n_rows) - v)
        ee = float(np.sum(e * e))
        rho = float(np.sum(e[1:] * e[:-1])) / ee if ee > 0.0 else 0.0
        rho = min(max(rho, 0.0), 0.99)
        s2 *= (1.0 + rho) / (1.0 - rho)
        # the offset the centring eliminated, at the lead's grid tick (the window's means):
        # mean F = K (sigma mean r + b - mean p) + D (sigma mean v_r - mean v)
        k_j, d_j = float(k[j]), float(d[j])
        offset = (
            (f_mean - d_j * (sj_ * vr_sum[j] / n_rows - v_mean)) / k_j
            - sj_ * r_sum[j] / n_rows
            + p_mean
        )
        return FigureFit(
            lead_s=float((self._lags[j] + shift) * self.dt_s),
            stiffness_n_per_m=k_j,
            damping_ns_per_m=float(max(d_j, 0.0)),
            scale=sj_,
            stiffness_std_n_per_m=math.sqrt(max(s2 * float(a22[j] / det[j]), 0.0)),
            damping_std_ns_per_m=math.sqrt(max(s2 * float(a11[j] / det[j]), 0.0)),
            offset_m=(float(offset[0]), float(offset[1])),
            window_s=float(ticks[-1] - ticks[0]) * self.dt_s,
        )

    def hand(self, t_s: float, min_window_s: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """The partner's hand by the last fit at music time ``t_s``: position and velocity.

        ``(sigma r(t + L) + b, sigma v_r(t + L))`` (x, y [m], vx, vy [m/s], world), the
        partner's own figure at their lead, scale and offset (the fit's ``L``, not the rate-
        limited phase); None before a fit, or while the last fit saw less than
        ``min_window_s`` of motion (a fit on a fraction of a second is not the partner's).
        """
        fit = self._fit
        if fit is None or fit.window_s < min_window_s:
            return None
        tau = t_s + fit.lead_s
        position = np.asarray(self._position(np.array([tau])), dtype=float).reshape(-1)[:2]
        velocity = np.asarray(self._velocity(np.array([tau])), dtype=float).reshape(-1)[:2]
        hand = fit.scale * position + np.asarray(fit.offset_m)
        return hand, fit.scale * velocity

    def step(
        self,
        t_s: float,
        force_world: np.ndarray,
        position_world: np.ndarray,
        velocity_world: np.ndarray,
    ) -> float:
        """Advance one tick; return the phase time for the next tick [s].

        Parameters
        ----------
        t_s
            Music time of this tick [s] (on the tick grid).
        force_world
            The measured handle force (fx [N], fy [N], ...), ``delay_s`` late, world frame.
        position_world, velocity_world
            The base's position (x [m], y [m], ...) and velocity (vx [m/s], vy [m/s], ...) now.
            A non-finite sample is skipped.
        """
        dt = self.dt_s
        tick = int(round(t_s / dt))
        p = np.asarray(position_world, dtype=float)[:2]
        v = np.asarray(velocity_world, dtype=float)[:2]
        if np.all(np.isfinite(p)) and np.all(np.isfinite(v)):
            self._motion.append((tick, p.copy(), v.copy()))
        f = np.asarray(force_world, dtype=float)[:2]
        old = self._motion[0] if self._motion else None
        if old is not None and old[0] == tick - self._n_delay and np.all(np.isfinite(f)):
            if self._rows and self._rows[-1][0] != old[0] - 1:
                self._rows.clear()  # a gap: the window restarts (its ticks are consecutive)
            self._rows.append((old[0], f.copy(), old[1], old[2]))
        if tick % self.fit_every == 0:
            out = self.fit()
            if out is not None:
                self._take_lead(out.lead_s)
                self._fit = out
        return self._advance(t_s)


class StartupGuard:
    """Until the partner is felt leading, the robot stays near its start: a start-up with a bound.

    At the start the partner cannot be felt for about 0.2 s (the dead-band, the torso's and the
    attitude filter's lag), so neither the passivity observer nor the braking reserve sees a
    partner who has not started: a robot that moves with the music walks into their hand
    unpaid. Against a hand at rest where the robot starts, of stiffness ``K <= K_max`` and
    damping ``D``, the energy the robot gives the person over a motion that stays within
    ``|p - p0| <= x_s`` is exactly ``K |p - p0|^2 / 2 + D int |v|^2 dt`` (the spring is
    conservative), so with ``x_s = sqrt(2 E_s / K_max)`` it is at most
    ``E_s + D int |v|^2 dt``, whatever the force estimate says.

    The guard keeps the planar distance from the start plus the stopping distance from the
    larger of the commanded and the measured speed, ``|p - p0| + s lag + s^2 / (2 a)``, within
    ``x_s``: the command is scaled down (to standing still) until it is. It releases the robot
    for good once the sensed force, ``delay_s`` old, is farther than ``release_force_n`` from
    every force a hand at rest at the start could have made then,
    ``{-K r - D v : 0 <= K <= K_max, 0 <= D <= D_max}`` (``r``, ``v`` the robot's offset from
    its start and its velocity when the force was sensed; a parallelogram): so with a sensing
    error below ``release_force_n`` a partner who has not started never releases it, and one
    who leads away does as soon as their force leaves that set (at the latest once it exceeds
    ``K_max x_s + D_max s_max + release_force_n``; at once when they pull away from the start).
    """

    def __init__(
        self,
        stiffness_max_n_per_m: float,
        energy_j: float,
        release_force_n: float,
        decel_mps2: float,
        lag_s: float,
        delay_s: float,
        dt_s: float,
        damping_max_ns_per_m: float = 80.0,
    ) -> None:
        if not (
            damping_max_ns_per_m >= 0.0
            and stiffness_max_n_per_m > 0.0
            and energy_j >= 0.0
            and release_force_n >= 0.0
            and decel_mps2 > 0.0
            and lag_s >= 0.0
            and delay_s >= 0.0
            and dt_s > 0.0
        ) or not all(map(math.isfinite, (stiffness_max_n_per_m, energy_j, decel_mps2))):
            raise ValueError(
                "need stiffness_max_n_per_m > 0, energy_j >= 0, release_force_n >= 0, "
                "decel_mps2 > 0 (finite), lag_s >= 0, delay_s >= 0, dt_s > 0 and "
                f"damping_max_ns_per_m >= 0, got {stiffness_max_n_per_m!r}, {energy_j!r}, "
                f"{release_force_n!r}, {decel_mps2!r}, {lag_s!r}, {delay_s!r}, {dt_s!r}, "
                f"{damping_max_ns_per_m!r}"
            )
        self.stiffness_max_n_per_m = float(stiffness_max_n_per_m)
        self.damping_max_ns_per_m = float(damping_max_ns_per_m)
        self.radius_m = math.sqrt(2.0 * energy_j / stiffness_max_n_per_m)
        """``x_s``: how far from its start the robot may be (with its stopping distance) [m]."""
        self.release_force_n = float(release_force_n)
        self.decel_mps2 = float(decel_mps2)
        self.lag_s = float(lag_s)
        self.delay_ticks = int(round(delay_s / dt_s))
        self.reset(None)

    def reset(self, start_xy: np.ndarray | None) -> None:
        """A new start at ``start_xy`` (x, y) [m] (None: the first :meth:`step`'s position)."""
        self._start = None if start_xy is None else np.array(start_xy[:2], dtype=float)
        self._offsets: collections.deque[tuple[np.ndarray, np.ndarray]] = collections.deque()
        self.released = False
        """True once the partner was felt leading away (for the rest of the run)."""
        self.release_tick: int | None = None
        """The tick (count of :meth:`step` calls before it) of the release, or None."""
        self._tick = 0

    def speed_max_mps(self, distance_m: float) -> float:
        """The largest speed [m/s] whose stopping distance fits within ``x_s - distance_m``."""
        room = self.radius_m - distance_m
        if room <= 0.0:
            return 0.0
        a, lag = self.decel_mps2, self.lag_s
        # s lag + s^2 / (2 a) = room
        return a * (math.sqrt(lag * lag + 2.0 * room / a) - lag)

    def distance_from_rest_n(
        self, force: np.ndarray, offset: np.ndarray, velocity: np.ndarray
    ) -> float:
        """How far [N] ``force`` is from ``{-K r - D v : 0 <= K <= K_max, 0 <= D <= D_max}``.

        ``r`` = ``offset`` [m] from the start, ``v`` = ``velocity`` [m/s]: every force a hand at
        rest at the start, of stiffness up to ``K_max`` and damping up to ``D_max``, makes on a
        robot there. A parallelogram (a segment or a point when ``r`` and ``v`` are parallel).
        """
        fx, fy = float(force[0]), float(force[1])
        ax, ay = (
            -self.stiffness_max_n_per_m * float(offset[0]),
            -self.stiffness_max_n_per_m * float(offset[1]),
        )
        bx, by = (
            -self.damping_max_ns_per_m * float(velocity[0]),
            -self.damping_max_ns_per_m * float(velocity[1]),
        )
        det = ax * by - ay * bx
        scale = max(abs(ax), abs(ay), abs(bx), abs(by), 1e-300)
        if abs(det) > 1e-12 * scale * scale:
            k = (fx * by - fy * bx) / det  # f = k a + d b
            d = (ax * fy - ay * fx) / det
            if 0.0 <= k <= 1.0 and 0.0 <= d <= 1.0:
                return 0.0
        corners = ((0.0, 0.0), (ax, ay), (ax + bx, ay + by), (bx, by))
        best = math.inf
        for i in range(4):
            (x0, y0), (x1, y1) = corners[i], corners[(i + 1) % 4]
            ex, ey = x1 - x0, y1 - y0
            n2 = ex * ex + ey * ey
            t = 0.0 if n2 == 0.0 else min(max(((fx - x0) * ex + (fy - y0) * ey) / n2, 0.0), 1.0)
            best = min(best, math.hypot(fx - x0 - t * ex, fy - y0 - t * ey))
        return best

    def step(
        self,
        position_xy: np.ndarray,
        velocity_xy: np.ndarray,
        cmd_world: np.ndarray,
        force_sensed_xy: np.ndarray,
    ) -> np.ndarray:
        """One tick: return the command (vx [m/s], vy [m/s], omega [rad/s]) after the guard.

        ``position_xy``, ``velocity_xy``: the base's measured planar position [m] and velocity
        [m/s]; ``force_sensed_xy``: the sensed (spring-law) handle force [N], world frame, which
        shows the force of ``delay_s`` ago. The yaw rate passes unchanged. Non-finite inputs
        stop the planar command while not released.
        """
        tick = self._tick
        self._tick += 1
        v = np.asarray(cmd_world, dtype=float).copy()
        if self.released:
            return v
        p = np.asarray(position_xy, dtype=float)[:2]
        if self._start is None:
            if not np.all(np.isfinite(p)):  # no start yet: wait for good odometry
                v[:2] = 0.0
                return v
            self._start = p.copy()
        r = p - self._start
        vel = np.asarray(velocity_xy, dtype=float)[:2]
        self._offsets.append((r, vel))
        r_sensed, v_sensed = self._offsets[0]
        if len(self._offsets) > self.delay_ticks:
            self._offsets.popleft()
        f = np.asarray(force_sensed_xy, dtype=float)[:2]
        if (
            np.all(np.isfinite(f))
            and np.all(np.isfinite(r_sensed))
            and np.all(np.isfinite(v_sensed))
            and self.distance_from_rest_n(f, r_sensed, v_sensed) >= self.release_force_n
        ):
            self.released = True
            self.release_tick = tick
            return v
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(v))):
            v[:2] = 0.0
            return v
        s_max = self.speed_max_mps(math.hypot(float(r[0]), float(r[1])))
        speed = math.hypot(float(v[0]), float(v[1]))
        if math.hypot(float(vel[0]), float(vel[1])) > s_max:
            v[:2] = 0.0  # already too fast to stop within x_s: brake
        elif speed > s_max:
            v[:2] *= s_max / speed
        return v


def sure_deceleration_mps2(jacobian_body: np.ndarray, wheel_accel_limit_radps2: float) -> float:
    """The planar deceleration [m/s^2] a base is sure of in every direction, at any heading.

    A wheel ``i`` turns at ``J_i . v`` for a planar body velocity ``v`` (``J_i`` the planar part
    of the Jacobian's row ``i``), so braking along the unit direction ``u`` at ``a`` asks wheel
    ``i`` for ``a |J_i . u|``, at most ``a |J_i|``: every wheel stays within its acceleration
    limit ``A`` in every direction (and whatever the heading does while braking) for
    ``a = A / max_i |J_i|`` (the largest row norm, the largest wheel speed per unit planar body
    speed). The spectral norm of ``J`` is the largest Euclidean norm of the *vector* of wheel
    speeds, larger than every row's: ``A / ||J||_2`` understates it (omni3: 1.02 instead of
    1.25 m/s^2 with the default drive). The yaw channel's own acceleration is not counted (the
    braking of the planar port leaves the yaw command as it is).
    """
    rows = np.asarray(jacobian_body, dtype=float)[:, :2]
    peak = float(np.max(np.hypot(rows[:, 0], rows[:, 1])))
    if not (peak > 0.0 and wheel_accel_limit_radps2 > 0.0):
        raise ValueError(
            f"need a Jacobian with a planar part and a positive acceleration limit, got row "
            f"norm {peak!r}, {wheel_accel_limit_radps2!r}"
        )
    return float(wheel_accel_limit_radps2) / peak


def compliant_stop(
    force_world: np.ndarray,
    cmd_prev_world: np.ndarray,
    dt_s: float,
    threshold_n: float,
    damping_ns_per_m: float,
    speed_max_mps: float,
    accel_max_mps2: float,
) -> np.ndarray:
    """The velocity of a stopped robot that yields to a pull instead of braking against it.

    While the supervisor holds a stop, the robot does nothing of its own, but a handle force above
    ``threshold_n`` moves it along that force as a damper, ``|v| = (|F| - threshold) / D`` capped
    at ``speed_max_mps`` (hand guiding: the person moves the robot), reached at most at
    ``accel_max_mps2`` from the previous command; the heading is held. Below the threshold it
    brakes at ``accel_max_mps2`` to rest. With the defaults the force a person needs to move a
    stopped robot stays far below ISO/TS 15066's quasi-static limit.

    Parameters
    ----------
    force_world
        Estimated handle force (fx [N], fy [N], ...), world frame.
    cmd_prev_world
        The previous command (vx [m/s], vy [m/s], omega [rad/s]), world frame.
    dt_s
        Control period [s].
    threshold_n, damping_ns_per_m, speed_max_mps, accel_max_mps2
        Yield threshold [N], damping [N s/m], speed cap [m/s] and acceleration bound [m/s^2].
    """
    f = np.asarray(force_world, dtype=float)[:2]
    prev = np.asarray(cmd_prev_world, dtype=float)
    prev = np.where(np.isfinite(prev), prev, 0.0)
    target = np.zeros(3)
    mag = float(np.hypot(*f)) if np.all(np.isfinite(f)) else 0.0
    if mag > threshold_n:
        speed = min((mag - threshold_n) / damping_ns_per_m, speed_max_mps)
        target[:2] = speed * f / mag
    step = target - prev
    size = float(np.linalg.norm(step[:2]))
    limit = accel_max_mps2 * dt_s
    if size > limit:
        step[:2] *= limit / size
    step[2] = float(np.clip(step[2], -limit * 4.0, limit * 4.0))  # yaw: 4 rad/s^2 per m/s^2
    return prev + step


def yield_to_force(
    force_world: np.ndarray,
    cmd_world: np.ndarray,
    onset_n: float,
    limit_n: float,
    speed_mps: float,
) -> np.ndarray:
    """The command with at least a minimum speed along a large handle force (no clamping).

    The smallest change of ``cmd_world`` whose planar component along the force
    ``F / |F|`` is at least ``v_min(|F|) = speed_mps * clip((|F| - onset_n) / (limit_n -
    onset_n), 0, 1)``: nothing below ``onset_n``, ``speed_mps`` from ``limit_n`` up (the safety
    supervisor's quasi-static stop force). The velocity added is along the force, so the port
    energy only grows (``F . dv >= 0``) and it composes with :class:`PassivityController`; it is
    at most ``speed_mps`` (a bounded extra admittance, no loop gain beyond it). A robot that keeps
    moving along a force at that speed is not clamping the person (ISO/TS 15066's quasi-static
    contact), whatever the corrector's reference does across the force.

    Parameters
    ----------
    force_world
        Estimated handle force (fx [N], fy [N], ...), world frame.
    cmd_world
        The command (vx [m/s], vy [m/s], omega [rad/s]), world frame.
    onset_n, limit_n
        Force [N] where the minimum speed starts to grow and where it reaches ``speed_mps``
        (``0 <= onset_n < limit_n``).
    speed_mps
        The minimum speed along the force at ``limit_n`` and above [m/s] (>= 0).
    """
    if not 0.0 <= onset_n < limit_n:
        raise ValueError(f"need 0 <= onset_n < limit_n [N], got {onset_n!r}, {limit_n!r}")
    if not speed_mps >= 0.0:
        raise ValueError(f"speed_mps must be >= 0 [m/s], got {speed_mps!r}")
    v = np.asarray(cmd_world, dtype=float).copy()
    f = np.asarray(force_world, dtype=float)[:2]
    mag = float(np.hypot(*f)) if np.all(np.isfinite(f)) else 0.0
    if mag <= onset_n or not np.all(np.isfinite(v)):
        return v
    unit = f / mag
    need = speed_mps * min(1.0, (mag - onset_n) / (limit_n - onset_n))
    along = float(unit @ v[:2])
    if along < need:
        v[:2] += (need - along) * unit
    return v


def wheel_guard(
    cmd_world: np.ndarray,
    wheel_prev_radps: np.ndarray,
    jacobian_world: np.ndarray,
    speed_limit_radps: float,
    accel_limit_radps2: float,
    dt_s: float,
) -> np.ndarray:
    """Bound a command to the wheels, in wheel space.

    Moves from the previous wheel speeds toward the command's by the largest fraction
    ``alpha`` in [0, 1] that keeps every wheel within the acceleration limit and the speed limit
    (the previous speeds are within it, so ``alpha = 0`` always is); returns the body twist of
    those wheel speeds in the world frame.
    """
    j = np.asarray(jacobian_world, dtype=float)
    prev = np.asarray(wheel_prev_radps, dtype=float)
    change = j @ np.asarray(cmd_world, dtype=float) - prev
    alpha = 1.0
    for p_i, c_i in zip(prev, change, strict=True):
        if c_i == 0.0:
            continue
        alpha = min(alpha, accel_limit_radps2 * dt_s / abs(c_i))
        room = (speed_limit_radps - p_i) if c_i > 0.0 else (speed_limit_radps + p_i)
        alpha = min(alpha, max(room, 0.0) / abs(c_i))
    out: np.ndarray = np.linalg.lstsq(j, prev + alpha * change, rcond=None)[0]
    return out


class StiffnessEstimator:
    """A running estimate of how stiffly the partner holds the handle [N/m].

    ``K = LPF(|dF|) / LPF(|dp|)``: the low-passed size of the change of the estimated handle force
    over a tick divided by the low-passed size of the robot's own displacement over that tick
    (first-order low-pass, time constant ``time_constant_s``). A stiff hold turns every
    centimetre the robot moves into a large change of force; a soft one into a small change. The
    partner's own motion also changes the force, so the estimate errs high (it reads the
    interaction as stiffer than the hold alone), which errs toward more damping: the safe side.
    Before the robot has moved ``min_motion_m`` (low-passed) the estimate is ``prior_n_per_m``.
    """

    def __init__(
        self,
        time_constant_s: float = 0.5,
        prior_n_per_m: float = 150.0,
        min_motion_m: float = 1e-4,
    ) -> None:
        if not time_constant_s > 0.0:
            raise ValueError(f"time_constant_s must be > 0 [s], got {time_constant_s!r}")
        self.time_constant_s = float(time_constant_s)
        self.prior_n_per_m = float(prior_n_per_m)
        self.min_motion_m = float(min_motion_m)
        self.reset()

    def reset(self) -> None:
        """Back to the prior."""
        self._df = 0.0
        self._dp = 0.0
        self._f_prev: np.ndarray | None = None

    @property
    def stiffness_n_per_m(self) -> float:
        """The current estimate [N/m]."""
        if self._dp < self.min_motion_m:
            return self.prior_n_per_m
        return self._df / self._dp

    def step(self, force_world: np.ndarray, velocity_world: np.ndarray, dt_s: float) -> float:
        """Add one tick: the estimated handle force [N] and the base velocity [m/s], world."""
        f = np.asarray(force_world, dtype=float)[:2]
        v = np.asarray(velocity_world, dtype=float)[:2]
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(v))):
            return self.stiffness_n_per_m
        if self._f_prev is not None:
            a = 1.0 - math.exp(-dt_s / self.time_constant_s)
            self._df += a * (float(np.hypot(*(f - self._f_prev))) - self._df)
            self._dp += a * (float(np.hypot(*v)) * dt_s - self._dp)
        self._f_prev = f.copy()
        return self.stiffness_n_per_m


@dataclass(frozen=True)
class ImpedanceEstimate:
    """The partner's impedance and motion as :class:`ImpedanceEstimator` sees them, world frame."""

    stiffness_n_per_m: float
    """``K``: how stiffly the partner holds [N/m] (>= 0)."""
    damping_ns_per_m: float
    """``D``: the partner's damping at the handle [N s/m] (>= 0)."""
    mass_kg: float
    """``M``: the apparent mass in the measured force [kg] (>= 0)."""
    stiffness_std_n_per_m: float
    """Standard deviation of the stiffness estimate [N/m]."""
    damping_std_ns_per_m: float
    """Standard deviation of the damping estimate [N s/m]."""
    force_n: np.ndarray
    """(2,) the filtered handle force of the last sample [N]."""
    force_rate_n_per_s: np.ndarray
    """(2,) ``g``: rate of change of the force if the robot stood still [N/s] (the partner's own
    motion, ``K v_partner + D a_partner``)."""

    def predict_force(
        self, displacement_m: np.ndarray, velocity_change_mps: np.ndarray, horizon_s: np.ndarray
    ) -> np.ndarray:
        """Predicted handle force ``F + g tau - K dp - D dv`` [N], (n, 2).

        After the robot moves by ``displacement_m`` (n, 2) and changes its velocity by
        ``velocity_change_mps`` (n, 2) over ``horizon_s`` (n,) [s] from the last sample; the
        partner's motion is extrapolated linearly.
        """
        tau = np.asarray(horizon_s, dtype=float).reshape(-1, 1)
        out: np.ndarray = (
            self.force_n
            + tau * self.force_rate_n_per_s
            - self.stiffness_n_per_m * np.asarray(displacement_m, dtype=float)
            - self.damping_ns_per_m * np.asarray(velocity_change_mps, dtype=float)
        )
        return out


KALMAN_IMPORTS = ("filterpy.kalman", "filterpy.common")
"""What :class:`ImpedanceEstimator` imports when it is built (lazily: filterpy.kalman imports
every filter of the package and scipy.stats, ~0.6 s); :func:`dancempc.simulate.preload` imports
them before a fork."""


class ImpedanceEstimator:
    """Online estimate of the partner's stiffness and damping: a Kalman filter.

    The partner holds the handle through an impedance, ``F = K (p_h - p) + D (v_h - v)``, toward
    their own hand at ``p_h`` moving at ``v_h`` (unknown); the force the robot measures also holds
    an inertial part, ``- M a`` (the torso's own inertia as the base accelerates and the arm's:
    an apparent mass ``M``). Written as ``F = c - D v - M a`` with ``c = K (p_h - p) + D v_h``,
    the force is linear in the state, and ``c`` changes by ``g dt - K dp`` over a tick in which
    the robot moves by ``dp`` (measured: the handle moves with the base): ``K`` enters through the
    robot's own displacement, never through its absolute position, so the filter is invariant
    under any rigid motion of the world. The state is
    ``(K, D, M, c_x, c_y, g_x, g_y, h_x, h_y)``: ``g`` and ``h = dg/dt`` are the partner's own
    motion (``g = K v_h + D a_h``), a partner of slowly changing acceleration (white noise of
    intensity ``partner_jerk * max(K, K0 / 10) / K0`` on ``dh/dt``: a stiffer hold turns the same
    motion into larger forces). ``K``, ``D`` and ``M`` are random walks (the forgetting: their
    variance grows by ``max(|K|, K0)^2`` (and likewise) per ``forgetting_time_s``, so old data
    lose weight on that time scale), one isotropic impedance for both planar axes; the
    measurement is the planar handle force (``force_noise_n`` per axis). They are identifiable
    from the robot's motion *relative to* a smoothly moving partner (what a smooth drift of ``c``
    cannot explain); when the robot only moves with the partner, their variances grow up to
    ``max(K, K0)^2`` (and likewise) and stop there (bounded forgetting: no wind-up). They are
    projected onto ``>= 0`` after every update; ``K`` and ``D`` are reported clipped to
    ``stiffness_max`` and ``damping_max``.

    This is recursive least squares with forgetting in its Kalman form (Ljung, *System
    Identification*, 2nd ed., sec. 11.2: random-walk parameters), on the environment-impedance
    model of Erickson, Weber & Sharf (IEEE T-RA 2003), with the partner's moving equilibrium as
    drifting states. The filter is filterpy's ``KalmanFilter`` (Joseph-form update); the tests
    check it against batch least squares on the same model.

    Parameters
    ----------
    prior_stiffness_n_per_m, prior_damping_ns_per_m, prior_mass_kg
        Prior means ``K0``, ``D0``, ``M0``; their standard deviations are the same values.
    force_noise_n
        Standard deviation of the force measurement per axis [N].
    estimate_mass
        Estimate ``M``; else it is pinned at 0 (it trades off against the partner's drift, so
        it costs accuracy of ``K`` when the measured force holds no inertial part).
    delay_s
        The force sensor's lag [s]: the force of a tick is matched with the base motion of
        ``delay_s`` earlier (a torso-tilt force estimate lags the true force by the torso's and
        the attitude filter's dynamics, which otherwise reads as negative damping).
    forgetting_time_s
        Time scale over which ``K``, ``D`` and ``M`` may change by about their own size [s];
        ``inf`` = constant parameters (plain recursive least squares).
    partner_jerk_n_per_s3
        Intensity of the white noise on ``dh/dt`` at ``K0`` [N/s^3 per sqrt(Hz)].
    stiffness_max_n_per_m, damping_max_ns_per_m
        Upper bounds of the reported estimates.
    """

    N_STATES = 9
    _C = (3, 4)
    _G = (5, 6)
    _H = (7, 8)

    PRIOR_STIFFNESS_N_PER_M = 150.0
    """The default prior stiffness (and its standard deviation) [N/m]."""
    PRIOR_DAMPING_NS_PER_M = 20.0
    """The default prior damping (and its standard deviation) [N s/m]."""

    def __init__(
        self,
        prior_stiffness_n_per_m: float = PRIOR_STIFFNESS_N_PER_M,
        prior_damping_ns_per_m: float = PRIOR_DAMPING_NS_PER_M,
        prior_mass_kg: float = 5.0,
        force_noise_n: float = 1.0,
        estimate_mass: bool = False,
        delay_s: float = 0.0,
        forgetting_time_s: float = 5.0,
        partner_jerk_n_per_s3: float = 100.0,
        stiffness_max_n_per_m: float = 5000.0,
        damping_max_ns_per_m: float = 500.0,
    ) -> None:
        checks = {
            "prior_stiffness_n_per_m": prior_stiffness_n_per_m,
            "prior_damping_ns_per_m": prior_damping_ns_per_m,
            "prior_mass_kg": prior_mass_kg,
            "force_noise_n": force_noise_n,
            "forgetting_time_s": forgetting_time_s,
            "partner_jerk_n_per_s3": partner_jerk_n_per_s3,
            "stiffness_max_n_per_m": stiffness_max_n_per_m,
            "damping_max_ns_per_m": damping_max_ns_per_m,
        }
        for name, value in checks.items():
            if not value > 0.0 or math.isnan(value):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        self.prior = np.array(
            [prior_stiffness_n_per_m, prior_damping_ns_per_m, prior_mass_kg], dtype=float
        )
        if not delay_s >= 0.0 or not math.isfinite(delay_s):
            raise ValueError(f"delay_s must be a finite delay >= 0 [s], got {delay_s!r}")
        self.estimate_mass = bool(estimate_mass)
        self.delay_s = float(delay_s)
        self.force_noise_n = float(force_noise_n)
        self.forgetting_time_s = float(forgetting_time_s)
        self.partner_jerk_n_per_s3 = float(partner_jerk_n_per_s3)
        self.stiffness_max_n_per_m = float(stiffness_max_n_per_m)
        self.damping_max_ns_per_m = float(damping_max_ns_per_m)
        self._dt: float | None = None
        self.reset()

    @property
    def _prior_used(self) -> np.ndarray:
        """The prior of (K, D, M); M's is 0 (pinned) unless ``estimate_mass``."""
        return self.prior if self.estimate_mass else self.prior * np.array([1.0, 1.0, 0.0])

    def reset(self) -> None:
        """Back to the prior."""
        from filterpy.kalman import KalmanFilter

        self._raw_v: np.ndarray | None = None
        kf = KalmanFilter(dim_x=self.N_STATES, dim_z=2)
        prior = self._prior_used
        kf.x[:3, 0] = prior
        # c, g, h start unknown (c is set from the first force below); K, D, M: one prior sigma
        kf.P = np.diag([*(prior**2), *([1e4] * 6)])
        kf.R = np.eye(2) * self.force_noise_n**2
        self._kf = kf
        self._last_p: np.ndarray | None = None
        self._last_v = np.zeros(2)
        self._motion: collections.deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = (
            collections.deque()
        )
        self._Hm = np.zeros((2, self.N_STATES))
        self._Hm[0, self._C[0]] = self._Hm[1, self._C[1]] = 1.0

    def transition(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(F, Q_partner)``: the state transition over ``dt_s`` and the partner's noise at ``K0``.

        ``F`` for a robot that does not move (``step`` fills in its displacement); the process
        noise of the partner's states from filterpy's ``Q_continuous_white_noise`` (order 3).
        """
        from filterpy.common import Q_continuous_white_noise

        f = np.eye(self.N_STATES)
        block = Q_continuous_white_noise(3, dt_s, self.partner_jerk_n_per_s3**2)
        q = np.zeros((self.N_STATES, self.N_STATES))
        for axis in (0, 1):
            c, g, h = self._C[axis], self._G[axis], self._H[axis]
            f[c, g] = f[g, h] = dt_s
            f[c, h] = 0.5 * dt_s**2
            idx = np.array([c, g, h])
            q[np.ix_(idx, idx)] = block
        return f, q

    def process_noise(self, dt_s: float) -> np.ndarray:
        """The process noise of the next step (it scales with the current estimate)."""
        x = self._kf.x[:3, 0]
        q = self._q_partner * (max(abs(float(x[0])), 0.1 * self.prior[0]) / self.prior[0]) ** 2
        if math.isfinite(self.forgetting_time_s):
            size = np.maximum(np.abs(x), self._prior_used)
            q[0, 0], q[1, 1], q[2, 2] = size**2 * (dt_s / self.forgetting_time_s)
        return q

    def regressor(self, velocity_mps: np.ndarray, accel_mps2: np.ndarray) -> np.ndarray:
        """``H`` (2, 9) of the measurement ``F = c - D v - M a = H x``."""
        h = self._Hm
        h[0, 1], h[1, 1] = -velocity_mps[0], -velocity_mps[1]
        h[0, 2], h[1, 2] = -accel_mps2[0], -accel_mps2[1]
        return h

    @property
    def estimate(self) -> ImpedanceEstimate:
        """The current estimate."""
        x = self._kf.x[:, 0]
        k = min(max(float(x[0]), 0.0), self.stiffness_max_n_per_m)
        d = min(max(float(x[1]), 0.0), self.damping_max_ns_per_m)
        # the model's partner force at the last sample, c - D v (inertial part left out)
        force = x[3:5] - x[1] * self._last_v
        return ImpedanceEstimate(
            stiffness_n_per_m=k,
            damping_ns_per_m=d,
            mass_kg=float(x[2]),
            stiffness_std_n_per_m=float(math.sqrt(max(self._kf.P[0, 0], 0.0))),
            damping_std_ns_per_m=float(math.sqrt(max(self._kf.P[1, 1], 0.0))),
            force_n=force,
            force_rate_n_per_s=x[5:7].copy(),
        )

    def partner_hand(
        self,
        position_world: np.ndarray,
        velocity_world: np.ndarray,
        stiffness_min_n_per_m: float = HAND_STIFFNESS_MIN_N_PER_M,
        offset_max_m: float = 0.5,
        speed_max_mps: float = 1.0,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The partner's hand now, relative to the base [m], and its velocity [m/s], world frame.

        The filter's last sample is ``delay_s`` old: the force now is predicted from it over the
        base's motion since (:meth:`ImpedanceEstimate.predict_force`), the partner's velocity is
        ``v_h = g / K`` (their acceleration neglected) and ``F = K (p_h - p) + D (v_h - v)`` gives
        ``p_h - p = (F + D (v - v_h)) / K``. ``K`` is taken at least ``stiffness_min_n_per_m``;
        the offset is capped at ``offset_max_m`` and the speed at ``speed_max_mps``. None before
        the first sample or for a non-finite position or velocity.
        """
        p = np.asarray(position_world, dtype=float)[:2]
        v = np.asarray(velocity_world, dtype=float)[:2]
        if self._last_p is None or not (np.isfinite(p).all() and np.isfinite(v).all()):
            return None
        est = self.estimate
        k = max(est.stiffness_n_per_m, stiffness_min_n_per_m)
        force = est.predict_force(
            (p - self._last_p)[None, :], (v - self._last_v)[None, :], np.array([self.delay_s])
        )[0]
        v_h = est.force_rate_n_per_s / k
        speed = float(np.hypot(*v_h))
        if speed > speed_max_mps:
            v_h = v_h * (speed_max_mps / speed)
        offset = (force + est.damping_ns_per_m * (v - v_h)) / k
        size = float(np.hypot(*offset))
        if size > offset_max_m:
            offset = offset * (offset_max_m / size)
        return offset, v_h

    def force_now(
        self, position_world: np.ndarray, velocity_world: np.ndarray
    ) -> np.ndarray | None:
        """The handle force now [N], (2,) world frame, the sensor's lag compensated.

        The filter's last sample (``delay_s`` old) predicted over the base's motion since
        (:meth:`ImpedanceEstimate.predict_force`). None before the first sample or for a
        non-finite position or velocity.
        """
        p = np.asarray(position_world, dtype=float)[:2]
        v = np.asarray(velocity_world, dtype=float)[:2]
        if self._last_p is None or not (np.isfinite(p).all() and np.isfinite(v).all()):
            return None
        out: np.ndarray = self.estimate.predict_force(
            (p - self._last_p)[None, :], (v - self._last_v)[None, :], np.array([self.delay_s])
        )[0]
        return out

    @property
    def state(self) -> np.ndarray:
        """The filter's state ``(K, D, M, c_x, c_y, g_x, g_y, h_x, h_y)`` (a copy)."""
        return np.asarray(self._kf.x[:, 0], dtype=float).copy()

    def step(
        self,
        force_world: np.ndarray,
        position_world: np.ndarray,
        velocity_world: np.ndarray,
        dt_s: float,
        accel_world: np.ndarray | None = None,
    ) -> ImpedanceEstimate:
        """Add one sample and return the new estimate.

        The handle force [N], the base position [m], velocity [m/s] and acceleration [m/s^2]
        (default: the change of velocity since the last sample over ``dt_s``), world frame (x and
        y are read). A non-finite sample is skipped (the filter only predicts).
        """
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0 [s], got {dt_s!r}")
        f = np.asarray(force_world, dtype=float)[:2]
        p = np.asarray(position_world, dtype=float)[:2]
        v = np.asarray(velocity_world, dtype=float)[:2]
        if accel_world is None:
            a = (v - self._raw_v) / dt_s if self._raw_v is not None else np.zeros(2)
        else:
            a = np.asarray(accel_world, dtype=float)[:2]
        self._raw_v = v.copy()
        if self.delay_s > 0.0:
            # the force measured now answers the motion of delay_s ago (the sensor's lag)
            self._motion.append((p.copy(), v.copy(), a.copy()))
            if len(self._motion) <= round(self.delay_s / dt_s):
                return self.estimate
            p, v, a = self._motion.popleft()
        finite = bool(
            np.isfinite(f).all() and np.isfinite(p).all() and np.isfinite(v).all()
            and np.isfinite(a).all()
        )  # fmt: skip
        if self._last_p is None:
            if not finite:
                return self.estimate
            c = self._C[0], self._C[1]
            prior = self._prior_used
            self._kf.x[c, 0] = f + prior[1] * v + prior[2] * a  # the first force
            self._last_p, self._last_v = p.copy(), v.copy()
        if self._dt != dt_s:
            self._F, self._q_partner = self.transition(dt_s)
            self._dt = dt_s
        kf = self._kf
        moved = p - self._last_p if finite else np.zeros(2)
        # c = K (p_h - p) + D v_h loses K times the robot's own displacement
        self._F[self._C[0], 0], self._F[self._C[1], 0] = -moved[0], -moved[1]
        kf.predict(F=self._F, Q=self.process_noise(dt_s))
        if finite:
            kf.update(f.reshape(2, 1), H=self.regressor(v, a))
            self._last_p, self._last_v = p.copy(), v.copy()
        x, P = kf.x[:, 0], kf.P
        # K, D, M >= 0: the estimate projected onto the physical set
        np.maximum(x[:3], 0.0, out=x[:3])
        # bounded forgetting: the variances never grow beyond max(|x|, prior)^2
        for i in (0, 1, 2):
            cap = max(abs(float(x[i])), self._prior_used[i]) ** 2
            if P[i, i] > cap:
                scale = math.sqrt(cap / P[i, i])
                P[i, :] *= scale
                P[:, i] *= scale
        return self.estimate
