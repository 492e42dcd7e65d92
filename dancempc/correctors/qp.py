"""The MPC tracking QP, written once with CasADi symbols and turned into fixed-sparsity matrices.

Frame
-----
Every tick the problem is posed in the *heading frame*: the world frame translated to the current
base position and rotated by the current heading ``theta0`` (x forward, y left). Positions,
velocities and accelerations of the QP are in that frame; the heading state is ``theta - theta0``.
The cost is invariant under that change of frame, so the Hessian never changes; the wheel rows are
``J_body @ R(theta_k - theta0)`` and are constant when the heading linearisation is ``frozen``.

Model
-----
A planar double integrator per axis, exact at the control period ``dt``:
state ``x = (px, py, th, vx, vy, w)``, input ``u = (ax, ay, alpha)``,
``p+ = p + dt v + dt^2/2 u``, ``v+ = v + dt u``. The command issued at stage ``k`` is the velocity
``v_{k+1} = v_k + dt u_k`` and it is applied at heading ``theta_k``.

Forms (built lazily, all from one function of the same symbols, so they are the same QP)
-------------------------------------------------------------------------------------
- ``sparse`` (OSQP, CasADi OSQP, the IPOPT reference):
  ``z = [x_0, u_0, s_0, x_1, u_1, s_1, ..., x_N]``, ``x_0`` pinned to the measured state by an
  equality row, ``s_k`` the slacks of the soft rows of stage ``k`` (one per row);
- ``dense`` (qpOASES, HPIPM): ``z = [u_0, s_0, ..., u_{N-1}, s_{N-1}]``, the states being the
  roll-out of the inputs;
- ``dense_soft`` (DAQP): ``z = [u_0, ..., u_{N-1}]`` and the soft rows flagged, for a solver that
  penalises their violation itself with the same ``w s + w_q s^2`` per row.

Cost (summed over stages; ``e`` = error)
----------------------------------------
``w_position |e_p,k|^2 + w_heading e_th,k^2 + w_velocity |v_k - v_tgt,k|^2`` for ``k = 1..N``,
``w_accel |u_k|^2 + w_jerk |u_k - u_{k-1}|^2`` for ``k = 0..N-1`` (``u_{-1}`` is the input applied
at the previous tick), ``w_terminal (|e_p,N|^2 + e_th,N^2)`` (or, with ``terminal_cost: dare``, the
Riccati cost-to-go of :func:`dare_terminal_cost` on the pose and velocity errors) and ``w_slack s +
w_slack_quadratic s^2`` for every slack (an exact L1 penalty: zero violation whenever the hard
problem is feasible and the multipliers are below ``w_slack``). The velocity target is eq. (8) with
the human velocity as a symbol: ``v_tgt = (1 - kappa) v_des + kappa v_human``, ``kappa = k1`` on
the axes the person drives, else 0 (the forms see ``v_tgt`` itself, so their data are affine in the
parameters). With a torso model (``torso_model`` and a linearisation given), ``w_tilt |tilt_k|^2``
adds the torso tilt (roll, pitch, twist) that the planned accelerations excite, predicted by the
discrete linearised torso dynamics from the corrector's own running estimate of that self-motion
tilt.

Constraints (per stage ``k = 0..N-1``)
--------------------------------------
- wheel acceleration (hard): ``|J R(th_k) v_{k+1} - J R(th_{k-1}) v_k| <= a_max dt``, with the
  wheel speeds of the previous command in place of ``J R(th_{-1}) v_0``;
- wheel speed (soft): ``|J R(th_k) v_{k+1}| <= w_max``;
- body speed (soft): an octagon inscribed in ``|v_xy| <= v_lim`` (``v_lim`` is a parameter:
  the normal or the reduced limit);
- yaw rate (soft): ``|w_{k+1}| <= w_lim``;
- differential drive (soft): zero lateral body velocity;
- dance floor (soft, optional): the predicted world position inside the rectangle.
Soft rows are normalised (by their limit), so their slacks are dimensionless (floor: metres).
The headings ``th_k`` of stage ``k >= 1`` are parameters (the linearisation point), ``th_0 = 0``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from dancempc.config import MpcConfig
from dancempc.robot.drive import Drive

__all__ = ["MpcQp", "QpParams", "NX", "NU", "dare_terminal_cost"]

NX = 6
NU = 3
_INF = np.inf
_BIG = 1e30
_OCTAGON = tuple(k * math.pi / 4.0 for k in range(4))


@dataclass
class QpParams:
    """The numeric parameters of one tick, heading frame (see the module docstring).

    Attributes
    ----------
    x0
        (6,) current state: (0, 0, 0, vx, vy, w) [m, rad, m/s, rad/s].
    pose_ref
        (N, 3) shifted reference pose at stages 1..N [m, rad].
    v_des
        (N, 3) desired velocity at stages 1..N (with the recovery rate of the offset) [m/s, rad/s].
    v_human
        (N, 3) predicted human velocity at stages 1..N [m/s, rad/s].
    kappa
        (3,) blend factor per axis: k1 where the person is active, else 0.
    theta_lin
        (N,) heading linearisation point of stage k relative to theta0 [rad] (entry 0 unused).
    wheel_prev
        (n_wheels,) wheel speeds of the previous command [rad/s].
    u_prev
        (3,) input applied at the previous tick [m/s^2, rad/s^2].
    speed_limit
        Body speed limit this tick [m/s].
    floor_frame
        (4,) world position of the heading frame's origin and cos, sin of theta0.
    torso_state
        (n_torso,) predicted self-motion torso state (torso model only).
    """

    x0: np.ndarray
    pose_ref: np.ndarray
    v_des: np.ndarray
    v_human: np.ndarray
    kappa: np.ndarray
    theta_lin: np.ndarray
    wheel_prev: np.ndarray
    u_prev: np.ndarray
    speed_limit: float
    floor_frame: np.ndarray
    torso_state: np.ndarray | None = None


def dare_terminal_cost(config: MpcConfig, dt_s: float) -> np.ndarray:
    """Terminal cost matrices from the discrete algebraic Riccati equation, (3, 2, 2).

    Per axis (x, y: ``w_position``; heading: ``w_heading``) the error of the tracked pose and
    velocity, ``e = (e_pose, e_velocity)``, follows the exact double integrator of the QP,
    ``e+ = A e + B u`` with ``A = [[1, dt], [0, 1]]``, ``B = [dt^2 / 2, dt]`` (the reference moving
    at its own velocity). With the stage cost ``e' Q e + w_accel u^2``, ``Q = diag(w_pose,
    w_velocity)``, the cost-to-go of the unconstrained infinite-horizon tracker is ``e' P e``, ``P``
    the stabilising solution of the DARE (python-control's ``dare``). The QP's stage ``N - 1``
    already charges ``e_N' Q e_N``, so the terminal cost is ``P - Q``: with it the horizon only
    has to see the constraints, not the convergence (Rawlings, Mayne & Diehl, *Model Predictive
    Control*, 2nd ed., sec. 2.2 and 2.5). Left out: the jerk and tilt terms, the constraints and
    the human blend (which changes the velocity target, not the error dynamics). ``Q`` gets
    1e-9 on its diagonal so that the DARE is well posed for any non-negative weights, ``R``
    at least 1e-9.
    """
    import control

    dt = float(dt_s)
    a = np.array([[1.0, dt], [0.0, 1.0]])
    b = np.array([[0.5 * dt * dt], [dt]])
    r = np.array([[max(config.w_accel, 1e-9)]])
    out = np.empty((3, 2, 2))
    for axis, w_pose in enumerate((config.w_position, config.w_position, config.w_heading)):
        q = np.diag([w_pose, config.w_velocity]) + 1e-9 * np.eye(2)
        p, _, _ = control.dare(a, b, q, r)
        p = 0.5 * (p + p.T)
        out[axis] = p - q
    return out


def _rot(theta: ca.SX) -> ca.SX:
    """World-to-body rotation of a (vx, vy, w) twist, symbolic."""
    c, s = ca.cos(theta), ca.sin(theta)
    return ca.vertcat(ca.horzcat(c, s, 0), ca.horzcat(-s, c, 0), ca.horzcat(0, 0, 1))


class MpcQp:
    """The MPC QP for one configuration: symbols, both forms, and fast numeric evaluators.

    Parameters
    ----------
    config
        MPC weights, horizon and limits.
    drive
        Wheel kinematics and limits.
    dt_s
        Control period [s].
    heading
        ``"frozen"`` (all stages at the current heading: constant matrices) or ``"plan"`` (the
        headings of stages 1..N-1 are parameters).
    """

    def __init__(
        self,
        config: MpcConfig,
        drive: Drive,
        dt_s: float,
        heading: str,
        torso: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        if heading not in ("frozen", "plan"):
            raise ValueError(f"heading must be 'frozen' or 'plan', got {heading!r}")
        self.config = config
        self.drive = drive
        self.dt_s = float(dt_s)
        self.heading = heading
        self.N = int(config.horizon)
        self.n_wheels = drive.n_wheels
        self.has_floor = config.floor is not None
        # discrete torso tilt model x+ = Ad x + Bd a_body (roll, pitch, twist first)
        self.torso = None if torso is None else (np.asarray(torso[0]), np.asarray(torso[1]))
        self.n_torso = 0 if self.torso is None else int(self.torso[0].shape[0])
        self.terminal = (
            dare_terminal_cost(config, self.dt_s) if config.terminal_cost == "dare" else None
        )
        """(3, 2, 2) terminal cost per axis (x, y, heading) on (pose error, velocity error), or
        None (``w_terminal`` on the pose error)."""
        self._build_params()
        self._sparse: _QpForm | None = None
        self._dense: _QpForm | None = None
        self._dense_soft: _QpForm | None = None
        self._velocity_hard: _QpForm | None = None
        self._sparse_nlp: tuple[ca.SX, ca.SX, _Rows] | None = None
        """The sparse form's symbols (decision vector, cost, rows), for the IPOPT reference."""

    # ----------------------------------------------------------------------------- symbols
    def _build_params(self) -> None:
        N, nw = self.N, self.n_wheels
        sym = ca.SX.sym
        self.p_x0 = sym("x0", NX)
        self.p_pose_ref = sym("pose_ref", 3, N)
        self.p_v_des = sym("v_des", 3, N)
        self.p_v_human = sym("v_human", 3, N)
        self.p_kappa = sym("kappa", 3)
        self.p_theta = sym("theta_lin", N) if self.heading == "plan" else ca.SX.zeros(N)
        self.p_wheel_prev = sym("wheel_prev", nw)
        self.p_u_prev = sym("u_prev", NU)
        self.p_speed = sym("speed_limit", 1)
        self.p_floor = sym("floor_frame", 4) if self.has_floor else ca.SX.zeros(4)
        self.p_torso = sym("torso_state", self.n_torso)
        parts = [
            self.p_x0,
            ca.vec(self.p_pose_ref),
            ca.vec(self.p_v_des),
            ca.vec(self.p_v_human),
            self.p_kappa,
        ]
        # symbols after the velocity targets, shared by the full (P) and reduced (R) parameters
        tail = [self.p_theta] if self.heading == "plan" else []
        tail += [self.p_wheel_prev, self.p_u_prev, self.p_speed]
        if self.has_floor:
            tail.append(self.p_floor)
        if self.n_torso:
            tail.append(self.p_torso)
        self.P = ca.vertcat(*parts, *tail)
        self.n_p = int(self.P.numel())
        # the QP itself sees the blended velocity target (eq. 8) as one symbol: its data are then
        # affine in the reduced parameters R, which makes the per-tick update a few matvecs
        self.p_v_tgt = sym("v_tgt", 3, N)
        self.v_tgt_of_P = (1 - self.p_kappa) * self.p_v_des + self.p_kappa * self.p_v_human
        self.R = ca.vertcat(self.p_x0, ca.vec(self.p_pose_ref), ca.vec(self.p_v_tgt), *tail)
        self.n_r = int(self.R.numel())

    def pack(self, prm: QpParams) -> np.ndarray:
        """Reduced parameter vector R of the QP forms (the blend of eq. 8 done here)."""
        N, nw = self.N, self.n_wheels
        kappa = np.asarray(prm.kappa, dtype=float)
        r = np.empty(self.n_r)
        r[:NX] = prm.x0
        i = NX + 3 * N
        r[NX:i] = np.reshape(prm.pose_ref, -1)
        r[i : i + 3 * N] = np.reshape((1.0 - kappa) * prm.v_des + kappa * prm.v_human, -1)
        i += 3 * N
        if self.heading == "plan":
            r[i : i + N] = prm.theta_lin
            i += N
        r[i : i + nw] = prm.wheel_prev
        r[i + nw : i + nw + NU] = prm.u_prev
        i += nw + NU
        r[i] = prm.speed_limit
        i += 1
        if self.has_floor:
            r[i : i + 4] = prm.floor_frame
            i += 4
        if self.n_torso:
            r[i:] = 0.0 if prm.torso_state is None else prm.torso_state
        return r

    def pack_full(self, prm: QpParams) -> np.ndarray:
        """Full parameter vector P (human velocity and blend factors as separate symbols)."""
        # casadi vec() stacks columns: column k = stage k (x, y, th) = row k of an (N, 3) array
        parts = [
            prm.x0,
            prm.pose_ref.ravel(),
            prm.v_des.ravel(),
            prm.v_human.ravel(),
            prm.kappa,
        ]
        if self.heading == "plan":
            parts.append(prm.theta_lin)
        parts += [prm.wheel_prev, prm.u_prev, np.atleast_1d(prm.speed_limit)]
        if self.has_floor:
            parts.append(prm.floor_frame)
        if self.n_torso:
            parts.append(np.zeros(self.n_torso) if prm.torso_state is None else prm.torso_state)
        return np.concatenate([np.asarray(p, dtype=float).ravel() for p in parts])

    def unpack_full(self, P: np.ndarray) -> QpParams:
        """:class:`QpParams` of a full vector (the inverse of :meth:`pack_full`; views of it)."""
        N, nw = self.N, self.n_wheels
        i = 0

        def take(n: int) -> np.ndarray:
            nonlocal i
            out = P[i : i + n]
            i += n
            return out

        x0 = take(NX)
        pose_ref = take(3 * N).reshape(N, 3)
        v_des = take(3 * N).reshape(N, 3)
        v_human = take(3 * N).reshape(N, 3)
        kappa = take(3)
        theta_lin = take(N) if self.heading == "plan" else np.zeros(N)
        wheel_prev = take(nw)
        u_prev = take(NU)
        speed = float(take(1)[0])
        floor = take(4) if self.has_floor else np.zeros(4)
        torso = take(self.n_torso) if self.n_torso else np.zeros(0)
        return QpParams(
            x0=x0,
            pose_ref=pose_ref,
            v_des=v_des,
            v_human=v_human,
            kappa=kappa,
            theta_lin=theta_lin,
            wheel_prev=wheel_prev,
            u_prev=u_prev,
            speed_limit=speed,
            floor_frame=floor,
            torso_state=torso,
        )

    # ------------------------------------------------------------------------- formulation
    def _problem(self, xs: list[ca.SX], us: list[ca.SX]) -> tuple[ca.SX, _Rows]:
        """Cost (without slacks) and stage rows of states x_0..x_N and inputs (any form)."""
        cfg, N, dt = self.config, self.N, self.dt_s
        J_body = ca.DM(self.drive.jacobian_body)
        w_max = self.drive.wheel_speed_limit_radps
        a_max = self.drive.wheel_accel_limit_radps2
        speed_scale = cfg.speed_limit_mps
        shrink = math.cos(math.pi / 8.0)
        lateral = self.drive.lateral_constraint_body
        rows = _Rows()
        cost = ca.SX(0)
        u_last = self.p_u_prev
        wheel_last = self.p_wheel_prev
        torso = self.p_torso
        for k in range(N):
            x, u = xs[k], us[k]
            v_next = x[3:6] + dt * u
            p_next = x[0:2] + dt * x[3:5] + 0.5 * dt * dt * u[0:2]
            theta_k = self.p_theta[k] if k > 0 else ca.SX(0)
            body = ca.mtimes(_rot(theta_k), v_next)
            wheel = ca.mtimes(J_body, body)
            # wheel acceleration (hard) against the previous command's wheel speeds
            rows.add((wheel - wheel_last) / (a_max * dt), -1.0, 1.0, k)
            # wheel speed (soft), normalised by its limit
            rows.add(wheel / w_max, -1.0, 1.0, k, soft=True)
            # body speed (soft): octagon inscribed in the circle of radius speed_limit
            bound = self.p_speed * (shrink / speed_scale)
            for phi in _OCTAGON:
                d = math.cos(phi) * v_next[0] + math.sin(phi) * v_next[1]
                rows.add(d / speed_scale, -bound, bound, k, soft=True)
            # yaw rate (soft)
            rows.add(v_next[2] / cfg.yaw_rate_limit_radps, -1.0, 1.0, k, soft=True)
            if lateral is not None:  # differential drive: no sideways velocity (soft)
                lat = ca.dot(ca.DM(lateral), body) / (w_max * self.drive.config.wheel_radius_m)
                rows.add(lat, 0.0, 0.0, k, soft=True)
            if self.has_floor:  # dance floor (soft), world position [m]
                x_min, x_max, y_min, y_max = cfg.floor  # type: ignore[misc]
                f = self.p_floor
                rows.add(f[0] + f[2] * p_next[0] - f[3] * p_next[1], x_min, x_max, k, soft=True)
                rows.add(f[1] + f[3] * p_next[0] + f[2] * p_next[1], y_min, y_max, k, soft=True)
            cost += cfg.w_accel * ca.sumsqr(u) + cfg.w_jerk * ca.sumsqr(u - u_last)
            if self.torso is not None:  # tilt the robot's own acceleration excites
                # body axes taken as the heading frame's over the horizon (keeps H constant)
                a_d, b_d = self.torso
                torso = ca.mtimes(ca.DM(a_d), torso) + ca.mtimes(ca.DM(b_d), u)
                cost += cfg.w_tilt * ca.sumsqr(torso[0:3])
            x1 = xs[k + 1]
            e_p = x1[0:2] - self.p_pose_ref[0:2, k]
            e_th = x1[2] - self.p_pose_ref[2, k]
            cost += cfg.w_position * ca.sumsqr(e_p) + cfg.w_heading * e_th**2
            cost += cfg.w_velocity * ca.sumsqr(x1[3:6] - self.p_v_tgt[:, k])
            if k == N - 1:
                if self.terminal is None:
                    cost += cfg.w_terminal * (ca.sumsqr(e_p) + e_th**2)
                else:  # the unconstrained tracker's cost-to-go from stage N (DARE)
                    e_v = x1[3:6] - self.p_v_tgt[:, k]
                    for axis, e_pos in enumerate((e_p[0], e_p[1], e_th)):
                        e = ca.vertcat(e_pos, e_v[axis])
                        cost += ca.mtimes([e.T, ca.DM(self.terminal[axis]), e])
            u_last = u
            wheel_last = wheel
        return cost, rows

    def _dynamics(self, x: ca.SX, u: ca.SX) -> ca.SX:
        dt = self.dt_s
        p = x[0:3] + dt * x[3:6] + 0.5 * dt * dt * u
        v = x[3:6] + dt * u
        return ca.vertcat(p, v)

    def _slack_cost(self, s: ca.SX) -> ca.SX:
        cfg = self.config
        return cfg.w_slack * ca.sum1(s) + cfg.w_slack_quadratic * ca.sumsqr(s)

    @staticmethod
    def _soften(rows: _Rows, idx: np.ndarray, s: ca.SX, out: _Rows, stage: int) -> None:
        """Append soft rows ``idx`` as ``g - s <= ub`` and ``g + s >= lb`` with slacks ``s``."""
        for j, i in enumerate(idx):
            g, lb, ub = rows.g[i], rows.lb[i], rows.ub[i]
            out.add(g - s[j], -_INF, ub, stage)
            out.add(g + s[j], lb, _INF, stage)

    @property
    def sparse(self) -> _QpForm:
        """Sparse form with explicit slacks, ``z = [x0, u0, s0, ..., u_{N-1}, s_{N-1}, xN]``."""
        if self._sparse is None:
            self._sparse = self._cached("sparse", lambda: self._build_sparse())
        return self._sparse

    @property
    def dense(self) -> _QpForm:
        """Condensed form with explicit slacks, ``z = [u0, s0, ..., u_{N-1}, s_{N-1}]``."""
        if self._dense is None:
            self._dense = self._cached("dense", lambda: self._build_dense(explicit_slack=True))
        return self._dense

    @property
    def dense_soft(self) -> _QpForm:
        """Condensed form without slack variables, ``z = [u0, ..., u_{N-1}]``.

        The soft rows are flagged (``soft``) for a solver that penalises their violation itself
        (DAQP) with ``w_slack s + w_slack_quadratic s^2`` per row, which is the same QP.
        """
        if self._dense_soft is None:
            self._dense_soft = self._cached(
                "dense_soft", lambda: self._build_dense(explicit_slack=False)
            )
        return self._dense_soft

    @property
    def velocity_hard(self) -> _QpForm:
        """Velocity form, soft rows hard (flagged ``soft``), no slacks: ``z = [v1, ..., vN]``.

        The QP written in the commanded velocities: ``u_k = (v_{k+1} - v_k) / dt`` and
        ``p_{k+1} = p_k + dt (v_k + v_{k+1}) / 2`` (the exact discretisation, rearranged), the
        positions condensed into the cost; every constraint row touches one or two stages, so
        ``A`` stays sparse (75 variables, 275 rows at N = 25, against 431 and 631 + 200 slack
        bounds in the sparse form). With the soft rows hard it is not the same QP, but its
        solution is the soft QP's (every slack zero) exactly when it is feasible and the
        multipliers of its soft rows are at most ``w_slack`` (the exact-penalty condition;
        :class:`~dancempc.correctors.backends.osqp_.OsqpBackend` checks it on a certified
        solution).
        """
        if self._velocity_hard is None:
            self._velocity_hard = self._cached("velocity_hard", lambda: self._build_velocity())
        return self._velocity_hard

    def _cached(self, name: str, build: Callable[[], _QpForm]) -> _QpForm:
        """The form ``name`` from the disk cache, else ``build()`` (and then stored).

        The key (:mod:`~dancempc.correctors.formcache`) holds everything the build reads: the
        configuration, the drive, the period, the heading mode, the torso model, the terminal cost.
        """
        from dancempc.correctors import formcache

        def arrays(values: Sequence[np.ndarray] | np.ndarray | None) -> bytes:
            if values is None:
                return b"none"
            items = [values] if isinstance(values, np.ndarray) else list(values)
            return b"".join(
                repr(np.shape(a)).encode() + np.ascontiguousarray(a, dtype=float).tobytes()
                for a in items
            )

        parts: list[str | bytes] = [
            name,
            self.config.model_dump_json(),
            type(self.drive).__qualname__,
            self.drive.config.model_dump_json(),
            repr(self.dt_s),
            self.heading,
            arrays(self.torso),
            arrays(self.terminal),
        ]
        return formcache.cached_form(parts, build)

    def _build_velocity(self) -> _QpForm:
        N, dt = self.N, self.dt_s
        vs = [ca.SX.sym(f"v{k + 1}", NU) for k in range(N)]
        xs = [self.p_x0]
        us = []
        for k in range(N):
            x = xs[-1]
            us.append((vs[k] - x[3:6]) / dt)
            xs.append(ca.vertcat(x[0:3] + 0.5 * dt * (x[3:6] + vs[k]), vs[k]))
        cost, rows = self._problem(xs, us)
        keys = [("v", k, j) for k in range(N) for j in range(NU)]
        z = ca.vertcat(*vs)
        n = int(z.numel())
        return _QpForm.build(
            "velocity_hard",
            z,
            cost,
            rows,
            np.full(n, -_INF),
            np.full(n, _INF),
            self.R,
            keys,
            inputs=ca.vertcat(*us),
            numeric=True,
        )

    def _build_sparse(self) -> _QpForm:
        N = self.N
        xs = [ca.SX.sym(f"x{k}", NX) for k in range(N + 1)]
        us = [ca.SX.sym(f"u{k}", NU) for k in range(N)]
        cost, rows = self._problem(xs, us)
        stages = np.asarray(rows.stage)
        soft = np.asarray(rows.soft)
        ns = int(np.count_nonzero(soft & (stages == 0)))
        ss = [ca.SX.sym(f"s{k}", ns) for k in range(N)]
        z_parts: list[ca.SX] = []
        keys: list[tuple[str, int, int]] = []
        for k in range(N):
            z_parts += [xs[k], us[k], ss[k]]
            keys += [("x", k, j) for j in range(NX)] + [("u", k, j) for j in range(NU)]
            keys += [("s", k, j) for j in range(ns)]
        z_parts.append(xs[N])
        keys += [("x", N, j) for j in range(NX)]
        out = _Rows()
        out.add(xs[0] - self.p_x0, 0.0, 0.0, -1)
        for k in range(N):
            out.add(self._dynamics(xs[k], us[k]) - xs[k + 1], 0.0, 0.0, k)
            idx = np.flatnonzero(stages == k)
            for i in idx[~soft[idx]]:
                out.add(rows.g[i], rows.lb[i], rows.ub[i], k)
            self._soften(rows, idx[soft[idx]], ss[k], out, k)
            cost += self._slack_cost(ss[k])
        z = ca.vertcat(*z_parts)
        lbz = np.array([0.0 if key[0] == "s" else -_INF for key in keys])
        form = _QpForm.build("sparse", z, cost, out, lbz, np.full(z.numel(), _INF), self.R, keys)
        self._sparse_nlp = (z, cost, out)
        return form

    def _build_dense(self, explicit_slack: bool) -> _QpForm:
        N = self.N
        us = [ca.SX.sym(f"u{k}", NU) for k in range(N)]
        xs = [self.p_x0]
        for k in range(N):
            xs.append(self._dynamics(xs[-1], us[k]))
        cost, rows = self._problem(xs, us)
        stages = np.asarray(rows.stage)
        soft = np.asarray(rows.soft)
        keys: list[tuple[str, int, int]] = []
        z_parts: list[ca.SX] = []
        if not explicit_slack:
            for k in range(N):
                z_parts.append(us[k])
                keys += [("u", k, j) for j in range(NU)]
            z = ca.vertcat(*z_parts)
            n = int(z.numel())
            return _QpForm.build(
                "dense_soft",
                z,
                cost,
                rows,
                np.full(n, -_INF),
                np.full(n, _INF),
                self.R,
                keys,
                numeric=True,
            )
        ns = int(np.count_nonzero(soft & (stages == 0)))
        out = _Rows()
        for k in range(N):
            s = ca.SX.sym(f"s{k}", ns)
            z_parts += [us[k], s]
            keys += [("u", k, j) for j in range(NU)] + [("s", k, j) for j in range(ns)]
            idx = np.flatnonzero(stages == k)
            for i in idx[~soft[idx]]:
                out.add(rows.g[i], rows.lb[i], rows.ub[i], k)
            self._soften(rows, idx[soft[idx]], s, out, k)
            cost += self._slack_cost(s)
        z = ca.vertcat(*z_parts)
        lbz = np.array([0.0 if key[0] == "s" else -_INF for key in keys])
        return _QpForm.build(
            "dense", z, cost, out, lbz, np.full(z.numel(), _INF), self.R, keys, numeric=True
        )

    # ---------------------------------------------------------------------------- decoding
    def rollout(self, x0: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """(N + 1, 6) states from x0 under the inputs (heading frame), vectorised.

        ``v_{k+1} = v_k + dt u_k`` is a running sum (the same additions as a loop) and
        ``p_{k+1} = p_k + dt (v_k + v_{k+1}) / 2`` (the exact double integrator) another.
        """
        dt = self.dt_s
        u = np.asarray(inputs, dtype=float)
        x = np.empty((u.shape[0] + 1, NX))
        x[0] = x0
        x[1:, 3:6] = dt * u
        np.cumsum(x[:, 3:6], axis=0, out=x[:, 3:6])
        x[1:, 0:3] = (0.5 * dt) * (x[:-1, 3:6] + x[1:, 3:6])
        np.cumsum(x[:, 0:3], axis=0, out=x[:, 0:3])
        return x

    # ----------------------------------------------------------------------- exact reference
    def ipopt_solver(self, **options: float) -> ca.Function:
        """CasADi + IPOPT (``nlpsol``) on the same symbolic problem (sparse form), tol 1e-10.

        Its parameter is the full vector of :meth:`pack_full`: the human velocity and the blend
        factors are symbols here, the blend of eq. (8) is part of the problem.
        """
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": 1e-10,
            "ipopt.acceptable_tol": 1e-10,
            "ipopt.hessian_constant": "yes",
            "ipopt.jac_c_constant": "yes",
            "ipopt.jac_d_constant": "yes",
            "ipopt.sb": "yes",
            "ipopt.max_iter": 500,
        }
        opts.update({f"ipopt.{k}": v for k, v in options.items()})
        if self._sparse_nlp is None:  # the form came from the disk cache: build its symbols
            self._build_sparse()
        assert self._sparse_nlp is not None
        z, cost, rows = self._sparse_nlp
        blend = (ca.vec(self.p_v_tgt), ca.vec(self.v_tgt_of_P))
        cost = ca.substitute(cost, *blend)
        # constant bounds for nlpsol: move parameter-dependent bounds into the rows
        g_parts, lbg, ubg = [], [], []
        for g, lb, ub in zip(rows.g, rows.lb, rows.ub, strict=True):
            lb_num = isinstance(lb, float | int)
            ub_num = isinstance(ub, float | int)
            if lb_num and ub_num:
                g_parts.append(g)
                lbg.append(float(lb))
                ubg.append(float(ub))
                continue
            if not (lb_num and math.isinf(float(lb))):
                g_parts.append(g - lb)
                lbg.append(0.0)
                ubg.append(_INF)
            if not (ub_num and math.isinf(float(ub))):
                g_parts.append(g - ub)
                lbg.append(-_INF)
                ubg.append(0.0)
        self._ipopt_bounds = (np.array(lbg), np.array(ubg))
        nlp = {"x": z, "p": self.P, "f": cost, "g": ca.vertcat(*g_parts)}
        return ca.nlpsol("mpc_ipopt", "ipopt", nlp, opts)

    def ipopt_inputs(self, solver: ca.Function, p: np.ndarray) -> tuple[np.ndarray, bool]:
        """Solve with IPOPT for a full parameter vector (:meth:`pack_full`); (N, 3) inputs, ok."""
        f = self.sparse
        lbg, ubg = self._ipopt_bounds
        res = solver(p=p, lbx=f.lbz, ubx=f.ubz, lbg=lbg, ubg=ubg)
        ok = bool(solver.stats()["success"])
        return f.inputs(np.asarray(res["x"]).ravel()), ok


class _Rows:
    """Accumulates constraint rows ``lb <= g <= ub`` (bounds: numbers or parameter expressions)."""

    def __init__(self) -> None:
        self.g: list[ca.SX] = []
        self.lb: list[Any] = []
        self.ub: list[Any] = []
        self.stage: list[int] = []
        self.soft: list[bool] = []

    def add(self, expr: ca.SX, lb: Any, ub: Any, stage: int, soft: bool = False) -> None:
        for i in range(expr.numel()):
            self.g.append(expr[i])
            self.lb.append(lb)
            self.ub.append(ub)
            self.stage.append(stage)
            self.soft.append(soft)


class _QpForm:
    """One form of the QP: ``min 0.5 z'Hz + q'z  s.t.  l <= A z <= u,  lbz <= z <= ubz``.

    ``H`` is constant. ``q``, ``l``, ``u`` and the nonzeros of ``A`` are functions of the reduced
    parameters ``R``; those affine in ``R`` (checked symbolically) are evaluated by one stacked
    sparse matrix-vector product, the others by a CasADi function through a buffer (no DM
    conversion), into preallocated arrays. Infinite bounds are +-1e30 (OSQP's and DAQP's
    infinity). ``soft`` flags rows whose violation the solver itself must penalise
    (``dense_soft`` only).
    """

    name: str
    n: int
    m: int
    H: sp.csc_matrix
    q: np.ndarray
    l: np.ndarray  # noqa: E741 - OSQP's name for the lower bounds
    u: np.ndarray
    A_nz: np.ndarray
    A_sparsity: ca.Sparsity
    A_varies: bool
    lbz: np.ndarray
    ubz: np.ndarray
    soft: np.ndarray
    eq: np.ndarray
    row_stage: np.ndarray
    row_shift: np.ndarray
    u_idx: np.ndarray
    keys: list[tuple[str, int, int]]
    r: np.ndarray
    _A_rows: np.ndarray
    _A_cols: np.ndarray
    _shift: np.ndarray
    _aff_out: np.ndarray
    _aff_J: sp.csr_matrix | None
    _aff_c: np.ndarray | None
    _buf: Any
    _eval: Any
    _buffered_keys: list[str]
    _buffered_fun: ca.Function | None
    _in_z: np.ndarray | None
    _in_r: np.ndarray | None
    _n_in: int
    _u_leading: bool

    @classmethod
    def build(
        cls,
        name: str,
        z: ca.SX,
        cost: ca.SX,
        rows: _Rows,
        lbz: np.ndarray,
        ubz: np.ndarray,
        R: ca.SX,
        keys: list[tuple[str, int, int]],
        inputs: ca.SX | None = None,
        numeric: bool = False,
    ) -> _QpForm:
        self = cls()
        self.name = name
        g = ca.vertcat(*rows.g)
        self.n = int(z.numel())
        self.m = int(g.numel())
        self.lbz = lbz
        self.ubz = ubz
        self.soft = np.asarray(rows.soft, dtype=bool)
        self.eq = np.array(
            [
                isinstance(lb, float | int) and isinstance(ub, float | int) and lb == ub
                for lb, ub in zip(rows.lb, rows.ub, strict=True)
            ],
            dtype=bool,
        )
        self.row_stage = np.asarray(rows.stage)
        self.keys = keys
        n_r = int(R.numel())
        zero = ca.DM.zeros(self.n)
        zR = ca.vertcat(z, R)
        if numeric:
            # condensed forms: H and a constant A are dense; evaluated numerically (columns of
            # forward derivatives) instead of CasADi's symbolic Hessian/Jacobian (seconds at N=100)
            grad = ca.gradient(cost, z)
            H_dense = _unit_columns(grad, z, zR, "the MPC Hessian must not depend on parameters")
            self.H = sp.csc_matrix(0.5 * (H_dense + H_dense.T))
        else:
            H_sym, grad = ca.hessian(cost, z)
            if ca.depends_on(H_sym, R):
                raise RuntimeError("the MPC Hessian must not depend on the parameters")
            self.H = _to_csc(ca.Function("H", [R], [H_sym])(ca.DM.zeros(n_r)))
        q_sym = ca.substitute(grad, z, zero)
        g0_sym = ca.substitute(g, z, zero)
        # bounds as one vector expression each (numbers, parameter expressions or +-1e30)
        finite_l = [not (isinstance(lb, float | int) and math.isinf(lb)) for lb in rows.lb]
        finite_u = [not (isinstance(ub, float | int) and math.isinf(ub)) for ub in rows.ub]
        lb_sx = ca.vertcat(*[lb if ok else -_BIG for lb, ok in zip(rows.lb, finite_l, strict=True)])
        ub_sx = ca.vertcat(*[ub if ok else _BIG for ub, ok in zip(rows.ub, finite_u, strict=True)])
        l_sym = lb_sx - g0_sym * ca.DM(np.asarray(finite_l, dtype=float))
        u_sym = ub_sx - g0_sym * ca.DM(np.asarray(finite_u, dtype=float))
        A_const = None
        if numeric and not ca.depends_on(ca.jtimes(g, z, ca.SX.sym("dz", self.n)), zR):
            A_const = sp.csc_matrix(_unit_columns(g, z, zR, ""))
            self.A_sparsity = ca.Sparsity(
                self.m, self.n, A_const.indptr.tolist(), A_const.indices.tolist()
            )
            A_vals = ca.SX.zeros(0)
            self.A_varies = False
        else:
            A_sym = ca.jacobian(g, z)
            self.A_sparsity = A_sym.sparsity()
            A_nz = A_sym.nonzeros()
            A_vals = ca.vertcat(*A_nz) if A_nz else ca.SX.zeros(0)  # type: ignore[call-overload]
            self.A_varies = bool(ca.depends_on(A_vals, R))
        self.r = np.zeros(n_r)
        outputs = {"q": q_sym, "l": l_sym, "u": u_sym, "A_nz": A_vals}
        affine: dict[str, tuple[sp.csr_matrix, np.ndarray]] = {}
        buffered: list[str] = []
        r0 = ca.DM.zeros(n_r)
        for key, expr in outputs.items():
            size = int(expr.numel())
            if size == 0 or not ca.depends_on(expr, R):  # constant (A when it does not vary)
                const = _dense_vector(ca.Function("c", [R], [expr])(r0), size)
                affine[key] = (sp.csr_matrix((size, n_r)), const)
                continue
            jac = ca.jacobian(expr, R)
            if ca.depends_on(jac, R):
                buffered.append(key)
                continue
            jac_num, const_dm = ca.Function("aff", [R], [jac, expr])(r0)
            # sparse all the way: a dense (rows x parameters) Jacobian made the N = 100 build
            # spend seconds in DM.full()
            affine[key] = (_to_csc(jac_num).tocsr(), _dense_vector(const_dm, size))
        # one stacked sparse matvec for every affine output that is not constant
        for key in affine:
            affine[key][0].eliminate_zeros()
        varying = [k for k, (jac, _) in affine.items() if jac.nnz > 0]
        sizes = {k: int(outputs[k].numel()) for k in outputs}
        self._aff_out = np.zeros(sum(sizes[k] for k in varying))
        offset = 0
        for key in varying:
            setattr(self, key, self._aff_out[offset : offset + sizes[key]])
            offset += sizes[key]
        for key in outputs:
            if key in varying:
                continue
            arr = np.zeros(sizes[key])
            if key in affine:
                arr[:] = affine[key][1]  # constant: evaluated once
            setattr(self, key, arr)
        if A_const is not None:
            self.A_nz = A_const.data.copy()
        self._aff_J = sp.vstack([affine[k][0] for k in varying], format="csr") if varying else None
        self._aff_c = np.concatenate([affine[k][1] for k in varying]) if varying else None
        self._buffered_keys = buffered
        self._buffered_fun = None
        if buffered:
            self._buffered_fun = ca.Function(f"qp_{name}", [R], [outputs[k] for k in buffered])
        self._bind()
        rows_, cols_ = self.A_sparsity.get_triplet()
        self._A_rows = np.asarray(rows_)
        self._A_cols = np.asarray(cols_)
        # decoding and warm-start shifts
        index = {key: i for i, key in enumerate(keys)}
        n_stage = 1 + max(k for _, k, _ in keys)
        self.u_idx = np.array(
            [
                [index[("u", k, j)] for j in range(NU)]
                for k in range(n_stage)
                if ("u", k, 0) in index
            ]
        )
        self._u_leading = bool(np.array_equal(self.u_idx.ravel(), np.arange(self.u_idx.size)))
        self._in_z = self._in_r = None
        if inputs is not None:  # inputs affine in (z, R): u = Dz z + Dr R
            fun = ca.Function("inputs", [z, R], [ca.jacobian(inputs, z), ca.jacobian(inputs, R)])
            d_z, d_r = fun(ca.DM.zeros(self.n), ca.DM.zeros(n_r))
            self._in_z = _to_csc(d_z).toarray()  # dense: small, faster than sparse here
            self._in_r = _to_csc(d_r).toarray()
            self._n_in = int(inputs.numel()) // NU
        self._shift = np.array(
            [index.get((kind, k + 1, j), i) for i, (kind, k, j) in enumerate(keys)]
        )
        stages = self.row_stage
        row_shift = np.arange(self.m)
        for k in range(int(stages.max(initial=-1))):
            src = np.flatnonzero(stages == k + 1)
            dst = np.flatnonzero(stages == k)
            if src.size == dst.size:
                row_shift[dst] = src
        self.row_shift = row_shift
        self.evaluate(np.zeros(n_r))
        return self

    def _bind(self) -> None:
        """Bind the buffered outputs' CasADi function to the form's own arrays (in place)."""
        self._buf = self._eval = None
        if self._buffered_fun is not None:
            self._buf, self._eval = self._buffered_fun.buffer()
            self._buf.set_arg(0, memoryview(self.r))  # type: ignore[arg-type]
            for i, key in enumerate(self._buffered_keys):
                self._buf.set_res(i, memoryview(getattr(self, key)))

    def evaluate(self, r: np.ndarray) -> None:
        """Evaluate q, l, u and the nonzeros of A for a reduced parameter vector."""
        self.r[:] = r
        if self._aff_J is not None and self._aff_c is not None:
            np.add(self._aff_J @ self.r, self._aff_c, out=self._aff_out)
        if self._buf is not None:
            self._eval()

    def inputs(self, z: np.ndarray) -> np.ndarray:
        """(N, 3) inputs of a solution ``z`` of this form (at the last evaluated parameters)."""
        if self._in_z is not None:
            u = self._in_z @ z + self._in_r @ self.r
            return u.reshape(self._n_in, NU)
        if self._u_leading:  # z starts with the inputs, stage by stage (dense_soft)
            return z[: self.u_idx.size].reshape(-1, NU)
        return z[self.u_idx]

    def shift(self, z: np.ndarray) -> np.ndarray:
        """A solution shifted by one stage (the last stage repeated), for warm starts."""
        return z[self._shift]

    def A_csc(self) -> sp.csc_matrix:
        """A at the last evaluated parameters, CSC (CasADi's nonzero order)."""
        colind = np.asarray(self.A_sparsity.colind())
        row = np.asarray(self.A_sparsity.row())
        return sp.csc_matrix((self.A_nz.copy(), row, colind), shape=(self.m, self.n))

    def A_dense(self) -> np.ndarray:
        """A at the last evaluated parameters, dense."""
        out = np.zeros((self.m, self.n))
        out[self._A_rows, self._A_cols] = self.A_nz
        return out


def _unit_columns(expr: ca.SX, v: ca.SX, free: ca.SX, message: str) -> np.ndarray:
    """The constant Jacobian of ``expr`` (affine in ``v``) as a dense array, numerically.

    Forward derivatives along every unit vector, one mapped evaluation (no symbolic Jacobian);
    raises RuntimeError with ``message`` if the derivative depends on any symbol of ``free``.
    """
    n, rows = int(v.numel()), int(expr.numel())
    dv = ca.SX.sym("dv", n)
    d = ca.densify(ca.jtimes(expr, v, dv))
    if ca.depends_on(d, free):
        raise RuntimeError(message or "the expression is not affine")
    out = np.zeros((n, rows))  # column-major (rows, n) buffer
    if n and rows:
        fun = ca.Function("unit_columns", [dv], [d]).map(n)
        eye = np.eye(n)
        buf, run = fun.buffer()
        buf.set_arg(0, memoryview(eye))  # type: ignore[arg-type,call-arg]
        buf.set_res(0, memoryview(out))  # type: ignore[arg-type,call-arg]
        run()
    return out.T


def _dense_vector(M: ca.DM, size: int) -> np.ndarray:
    """A CasADi column (possibly with structural zeros) as a dense (size,) array."""
    out = np.zeros(size)
    if size:
        sparsity = M.sparsity()
        out[np.asarray(sparsity.row(), dtype=int)] = np.asarray(M.nonzeros(), dtype=float)
    return out


def _to_csc(M: ca.DM) -> sp.csc_matrix:
    sparsity = M.sparsity()
    colind = np.asarray(sparsity.colind())
    row = np.asarray(sparsity.row())
    return sp.csc_matrix((np.asarray(M.nonzeros()), row, colind), shape=M.shape)
