"""MPC corrector: the QP against an independent solver, the limits in closed loop, recovery,
soft constraints, and the fallback path."""

from __future__ import annotations

import math
import time
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.clock import StepClock
from dancempc.config import DriveConfig, MpcConfig, OsqpSettings, SolverConfig
from dancempc.correctors.backends import make_backend
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.mpc import MpcCorrector, force_failure
from dancempc.robot.drive import Drive

DT = 0.02
DRIVE = Drive(DriveConfig())
W_MAX = DRIVE.wheel_speed_limit_radps
A_MAX = DRIVE.wheel_accel_limit_radps2
LIMIT_TOL = 1e-6


class Line:
    """Straight line along x at ``speed`` [m/s] starting at ``t0`` (at rest before)."""

    duration_s = 60.0

    def __init__(self, speed: float = 0.3, t0: float = 0.0) -> None:
        self.speed, self.t0 = speed, t0

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        x = self.speed * np.maximum(t - self.t0, 0.0)
        return np.stack([x, 0.0 * x, 0.0 * x], axis=-1)

    def velocity(self, t: float | np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        v = np.where(t >= self.t0, self.speed, 0.0)
        return np.stack([v, 0.0 * v, 0.0 * v], axis=-1)


class Circle:
    """Circle of radius r [m] at rate w [rad/s], heading along the tangent."""

    duration_s = 60.0

    def __init__(self, radius_m: float = 0.6, rate_radps: float = 0.6) -> None:
        self.r, self.w = radius_m, rate_radps

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        a = self.w * np.asarray(t, dtype=float)
        return np.stack([self.r * np.sin(a), self.r * (1 - np.cos(a)), a], axis=-1)

    def velocity(self, t: float | np.ndarray) -> np.ndarray:
        a = self.w * np.asarray(t, dtype=float)
        rw = self.r * self.w
        return np.stack([rw * np.cos(a), rw * np.sin(a), self.w + 0.0 * a], axis=-1)


def corrector(backend: str = "osqp", reference=None, **mpc) -> MpcCorrector:
    solver = SolverConfig(backend=backend, time_budget_s=1.0)  # no wall-clock fallbacks in CI
    return MpcCorrector(MpcConfig(**mpc), solver, reference or Circle(), DRIVE, DT)


def closed_loop(c: MpcCorrector, ticks: int, push=None, pose0=None, lag_s: float = 0.03):
    """Kinematic stand-in plant: the base velocity follows the command with a first-order lag.

    ``push(t) -> (q_human, active)``. Returns per-tick arrays of poses, commands, outputs.
    """
    pose = np.zeros(3) if pose0 is None else np.asarray(pose0, float).copy()
    vel = np.zeros(3)
    c.reset(pose)
    gain = -math.expm1(-DT / lag_s)
    poses, cmds, outs = [], [], []
    for k in range(ticks):
        t = k * DT
        q_h, active = push(t) if push else (np.zeros(3), np.zeros(3, bool))
        out = c.step(
            CorrectorInput(
                t_s=t,
                pose=pose.copy(),
                velocity=vel.copy(),
                q_human=np.asarray(q_h, float),
                human_active=np.asarray(active, bool),
            )
        )
        poses.append(pose.copy())
        cmds.append(out.cmd.copy())
        outs.append(out)
        vel = vel + gain * (out.cmd - vel)
        pose = pose + DT * vel
    return np.array(poses), np.array(cmds), outs


def commanded_wheels(poses: np.ndarray, cmds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wheel speeds of each command at the heading it was issued, and their rate of change."""
    wheels = np.array([DRIVE.jacobian_world(p[2]) @ c for p, c in zip(poses, cmds, strict=True)])
    accels = np.diff(np.vstack([np.zeros(DRIVE.n_wheels), wheels]), axis=0) / DT
    return wheels, accels


def strong_push(t: float):
    on = 1.0 <= t < 2.5
    return (np.array([0.6, 0.4, 0.8]) if on else np.zeros(3)), np.array([on, on, on])


@cache
def pushed_tick() -> tuple:
    """A corrector mid-push on a fast circle, with its QP parameters of the last tick."""
    c = corrector("daqp", Circle(0.5, 1.0), heading_linearisation="plan")
    closed_loop(c, 70, strong_push)
    return c, c.last_params


# ----------------------------------------------------------------------- QP vs IPOPT


@cache
def ipopt_solution() -> np.ndarray:
    c, prm = pushed_tick()
    u, ok = c.qp.ipopt_inputs(c.qp.ipopt_solver(), c.qp.pack_full(prm))
    assert ok
    return u


def test_pushed_tick_is_constrained():
    """The tick used for the cross-checks has wheel limits active (else it would prove little)."""
    c, prm = pushed_tick()
    u = ipopt_solution()
    x = c.qp.rollout(prm.x0, u)
    wheel_ratio = np.abs(x[1:, 3:6] @ DRIVE.jacobian_body.T).max() / W_MAX
    accel_ratio = np.abs(u @ DRIVE.jacobian_body.T).max() / A_MAX
    assert wheel_ratio > 0.95 or accel_ratio > 0.95


@pytest.mark.parametrize(
    ("backend", "tol"),
    [
        ("osqp", 1e-4),
        ("daqp", 1e-6),
        ("casadi-osqp", 1e-4),
        ("casadi-qpoases", 1e-6),
        ("casadi-hpipm", 1e-6),
    ],
)
def test_backend_matches_ipopt(backend, tol):
    """For one tick, each backend's input sequence equals CasADi + IPOPT on the same problem."""
    c, prm = pushed_tick()
    solver = SolverConfig(backend=backend, osqp=OsqpSettings(eps_abs=1e-6, eps_rel=1e-6))
    sol = make_backend(c.qp, solver).solve(c.qp.pack(prm))
    assert sol.found, sol.status
    np.testing.assert_allclose(sol.inputs, ipopt_solution(), rtol=0, atol=tol)


def test_default_osqp_settings_accurate_on_pushed_tick():
    """OSQP at its tuned default settings gives the applied input within 1e-3 of the exact one."""
    c, prm = pushed_tick()
    sol = make_backend(c.qp, SolverConfig(backend="osqp")).solve(c.qp.pack(prm))
    assert sol.found
    np.testing.assert_allclose(sol.inputs[0], ipopt_solution()[0], rtol=0, atol=1e-3)


def test_osqp_hard_first_is_certified_exact():
    """On the constrained pushed tick OSQP's hard-first path answers: certified, so exact (IPOPT's
    tolerance), with the same result as the soft QP with its slacks (``hard_first: false``)."""
    c, prm = pushed_tick()
    sol = make_backend(c.qp, SolverConfig(backend="osqp")).solve(c.qp.pack(prm))
    assert sol.found and sol.status == "solved"
    assert sol.extras["soft"] == 0.0 and "certified" in sol.raw_status
    np.testing.assert_allclose(sol.inputs, ipopt_solution(), rtol=0, atol=1e-6)
    soft = SolverConfig(
        backend="osqp", osqp=OsqpSettings(hard_first=False, eps_abs=1e-6, eps_rel=1e-6)
    )
    sol_soft = make_backend(c.qp, soft).solve(c.qp.pack(prm))
    assert sol_soft.found and sol_soft.extras["soft"] == 1.0
    np.testing.assert_allclose(sol_soft.inputs, sol.inputs, rtol=0, atol=1e-4)


def test_osqp_small_slack_weight_takes_the_soft_qp():
    """With w_slack below the soft rows' multipliers the exact-penalty condition fails: the
    hard-first answer is refused, the soft QP (slacks > 0) is solved, and it equals IPOPT's."""
    c = corrector("daqp", Circle(0.5, 1.0), heading_linearisation="plan", w_slack=0.5)
    closed_loop(c, 70, strong_push)
    prm = c.last_params
    u, ok = c.qp.ipopt_inputs(c.qp.ipopt_solver(), c.qp.pack_full(prm))
    assert ok
    solver = SolverConfig(backend="osqp", osqp=OsqpSettings(eps_abs=1e-6, eps_rel=1e-6))
    sol = make_backend(c.qp, solver).solve(c.qp.pack(prm))
    assert sol.found and sol.extras["soft"] == 1.0
    slacks = sol.z[np.isfinite(c.qp.sparse.lbz)]
    assert slacks.max() > 1e-4  # the soft rows are violated: the hard QP's answer would be wrong
    np.testing.assert_allclose(sol.inputs, u, rtol=0, atol=1e-4)


def test_frozen_heading_daqp_equals_osqp():
    """With the frozen heading (constant matrices) DAQP and OSQP solve the same QP."""
    c = corrector("daqp", Circle(0.5, 1.0), heading_linearisation="frozen")
    closed_loop(c, 70, strong_push)
    prm = c.last_params
    u, ok = c.qp.ipopt_inputs(c.qp.ipopt_solver(), c.qp.pack_full(prm))
    assert ok and not c.qp.dense_soft.A_varies and not c.qp.sparse.A_varies
    assert not c.qp.velocity_hard.A_varies
    for backend, tol in (("daqp", 1e-6), ("osqp", 1e-4)):
        solver = SolverConfig(backend=backend, osqp=OsqpSettings(eps_abs=1e-6, eps_rel=1e-6))
        sol = make_backend(c.qp, solver).solve(c.qp.pack(prm))
        np.testing.assert_allclose(sol.inputs, u, rtol=0, atol=tol)


# ----------------------------------------------------------------------- closed loop


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
def test_limits_hold_in_closed_loop(backend):
    """Under a fast circle and a strong push every commanded wheel speed/accel is within limit."""
    c = corrector(backend, Circle(0.5, 1.0))
    poses, cmds, outs = closed_loop(c, 200, strong_push)
    wheels, accels = commanded_wheels(poses, cmds)
    assert np.all(np.isfinite(cmds))
    assert np.abs(wheels).max() <= W_MAX + LIMIT_TOL
    assert np.abs(accels).max() <= A_MAX + LIMIT_TOL
    # the limits were really in play: the wheels reached their speed limit
    assert np.abs(wheels).max() >= 0.99 * W_MAX
    # and the unconstrained blend of eq. (8) would have asked for more than the wheels can give
    ref = Circle(0.5, 1.0)
    t = 2.0
    blend = 0.4 * ref.velocity(t) + 0.6 * strong_push(t)[0]
    assert np.abs(DRIVE.jacobian_world(ref.pose(t)[2]) @ blend).max() > W_MAX
    assert c.n_fallbacks == 0


def test_untouched_tracks_reference_exactly():
    """Untouched, pose_ref is the reference pose and the robot converges onto it."""
    ref = Circle()
    c = corrector("osqp", ref)
    poses, _cmds, outs = closed_loop(c, 150)
    for k, out in enumerate(outs):
        np.testing.assert_array_equal(out.pose_ref, ref.pose(k * DT))
    err = np.linalg.norm(poses[-50:, :2] - ref.pose(DT * np.arange(100, 150))[:, :2], axis=1)
    assert err.max() < 0.01


def _push_then_release(t: float):
    on = 0.5 <= t < 1.5
    return (np.array([0.3, 0.2, 0.0]) if on else np.zeros(3)), np.array([on, on, False])


def test_recovery_rejoins_path_within_two_seconds():
    """With recovery on, the robot is within 2 cm of the music-timed path 2 s after release."""
    ref = Line(0.2)
    c = corrector("osqp", ref, recovery_time_constant_s=0.4)
    poses, _cmds, outs = closed_loop(c, 200, _push_then_release)
    assert (
        max(np.linalg.norm(o.pose_ref[:2] - ref.pose(k * DT)[:2]) for k, o in enumerate(outs))
        > 0.05
    )  # the push moved the path
    k_back = int(round(3.5 / DT))
    dist = np.linalg.norm(poses[k_back:, :2] - ref.pose(DT * np.arange(k_back, 200))[:, :2], axis=1)
    assert dist.max() <= 0.02


def test_time_constant_zero_keeps_offset():
    """With recovery time constant 0 the accepted offset is kept for ever, like the paper."""
    ref = Line(0.2)
    c = corrector("osqp", ref, recovery_time_constant_s=0.0)
    poses, _cmds, outs = closed_loop(c, 200, _push_then_release)
    offsets = np.array([o.pose_ref - ref.pose(k * DT) for k, o in enumerate(outs)])
    after = offsets[int(1.5 / DT) + 1 :]
    assert np.linalg.norm(after[0, :2]) > 0.05
    np.testing.assert_allclose(after, np.broadcast_to(after[0], after.shape), atol=1e-12)
    final = poses[-1, :2] - ref.pose(199 * DT)[:2]
    np.testing.assert_allclose(final, after[0, :2], atol=0.01)


def test_start_above_speed_limit_is_solved():
    """Starting above the wheel and body speed limits, the soft-constrained QP is still solved
    and the command slows down at the maximum wheel deceleration."""
    c = corrector("osqp", Line(0.0), recovery_time_constant_s=0.0)
    pose = np.zeros(3)
    v0 = np.array([1.0, 0.0, 0.0])  # wheels would need 1.0 / 0.6 = 1.7 x their speed limit
    c.reset(pose, velocity0=v0)
    wheels_prev = DRIVE.jacobian_world(0.0) @ v0
    for k in range(5):
        out = c.step(
            CorrectorInput(
                t_s=k * DT,
                pose=pose,
                velocity=v0,
                q_human=np.zeros(3),
                human_active=np.zeros(3, bool),
            )
        )
        assert out.status == "solved" and out.fallback == ""
        wheels = DRIVE.jacobian_world(0.0) @ out.cmd
        np.testing.assert_allclose(np.abs(wheels - wheels_prev).max(), A_MAX * DT, rtol=1e-4)
        assert np.abs(wheels).max() < np.abs(wheels_prev).max()
        wheels_prev = wheels


def test_max_iter_one_takes_fallback_and_stays_within_limits():
    """With max_iter = 1 the solver never finishes: the fallback runs, finite and within limits."""
    solver = SolverConfig(backend="osqp", osqp=OsqpSettings(max_iter=1), time_budget_s=1.0)
    c = MpcCorrector(MpcConfig(), solver, Circle(), DRIVE, DT)
    poses, cmds, outs = closed_loop(c, 60, strong_push)
    assert all(o.status == "max_iter" and o.fallback in ("shifted_plan", "brake") for o in outs)
    assert c.fallback_counts["brake"] == 60
    wheels, accels = commanded_wheels(poses, cmds)
    assert np.all(np.isfinite(cmds))
    assert np.abs(wheels).max() <= W_MAX + LIMIT_TOL
    assert np.abs(accels).max() <= A_MAX + LIMIT_TOL


def test_forced_failure_uses_plan_then_brakes_at_max_decel():
    """A forced failure: bounded shifted-plan commands for 3 ticks, then braking at max decel."""
    c = corrector("daqp", Line(0.4))
    first = 60
    c.fault_injector = force_failure(range(first, 200))
    poses, cmds, outs = closed_loop(c, 100)
    wheels, accels = commanded_wheels(poses, cmds)
    assert [o.fallback for o in outs[first : first + 4]] == ["shifted_plan"] * 3 + ["brake"]
    assert all(o.status == "forced_failure" for o in outs[first:])
    assert np.abs(wheels).max() <= W_MAX + LIMIT_TOL
    assert np.abs(accels).max() <= A_MAX + LIMIT_TOL
    peaks = np.abs(wheels).max(axis=1)
    assert peaks[first - 1] > 0.5 * W_MAX * 0.4 / 0.6
    braking = peaks[first + 3 :]
    expected = np.maximum(peaks[first + 2] - A_MAX * DT * np.arange(1, braking.size + 1), 0.0)
    np.testing.assert_allclose(braking, expected, atol=1e-9)
    assert braking[-1] == 0.0
    assert c.fallback_counts == {"shifted_plan": 3, "brake": 100 - first - 3}


def test_non_finite_measurement_never_gives_non_finite_command():
    """A NaN pose makes the corrector brake; the command stays finite."""
    c = corrector("daqp", Line(0.3))
    closed_loop(c, 30)
    out = c.step(
        CorrectorInput(
            t_s=0.6,
            pose=np.array([np.nan, 0.0, 0.0]),
            velocity=np.zeros(3),
            q_human=np.zeros(3),
            human_active=np.zeros(3, bool),
        )
    )
    assert np.all(np.isfinite(out.cmd)) and out.fallback in ("shifted_plan", "brake")


# -------------------------------------------------------------------- full simulation


def _sim(name: str, **updates):
    from conftest import cached_run

    return cached_run(name, tuple(sorted(updates.items()))).data


def test_strong_push_mpc_within_wheel_limits_paper_not():
    """On strong_push every commanded wheel speed and acceleration stays within its limit in MPC
    mode at every tick, while the paper's corrector asks for more than the wheels can give."""
    mpc = _sim("strong_push", **{"corrector.mode": "mpc"})
    paper = _sim("strong_push", **{"corrector.mode": "paper"})
    assert np.all(mpc["wheel_speed_ratio_max"] <= 1.0 + LIMIT_TOL)
    assert np.all(mpc["wheel_accel_ratio_max"] <= 1.0 + LIMIT_TOL)
    assert paper["wheel_speed_ratio_max"].max() > 1.1
    assert paper["wheel_accel_ratio_max"].max() > 2.0
    assert set(mpc["solver_status"]) <= {"solved", "solved_inaccurate", "max_iter", "time_limit"}


def _path_distance(d) -> np.ndarray:
    return np.hypot(d["x_m"] - d["x_des_m"], d["y_m"] - d["y_des_m"])


def test_simulated_recovery_rejoins_music_timed_path():
    """Full simulation of ccl_push (60 N) in MPC mode: back within 2 cm of the music-timed path no
    later than 2 s after the push ends; with time constant 0 the offset is kept."""
    push_end = 1.5 + 2.0
    common = {
        "corrector.mode": "mpc",
        "solver.backend": "daqp",
        "human.windows.0.magnitude_n": 60.0,
    }
    d = _sim("ccl_push", **common)
    late = d["t_s"] >= push_end + 2.0
    assert _path_distance(d)[d["t_s"] < push_end].max() > 0.05  # the push moved the robot
    assert _path_distance(d)[late].max() <= 0.02
    kept = _sim("ccl_push", **common, **{"corrector.mpc.recovery_time_constant_s": 0.0})
    offset = np.column_stack([kept["x_ref_m"] - kept["x_des_m"], kept["y_ref_m"] - kept["y_des_m"]])
    assert np.linalg.norm(offset[late], axis=1).min() > 0.05
    np.testing.assert_allclose(
        offset[late], np.broadcast_to(offset[late][0], offset[late].shape), atol=1e-3
    )
    assert _path_distance(kept)[late].min() > 0.05


# ----------------------------------------------------------------------- torso model


def _torso_linearisation() -> tuple[np.ndarray, np.ndarray]:
    """Spring-mounted torso about upright: per axis I th'' + D th' + (K - m g l) th = -m l a."""
    inertia = np.array([3.2, 3.2, 0.6])
    stiffness = np.array([600.0, 600.0, 80.0]) - np.array([20 * 9.81 * 0.35] * 2 + [0.0])
    damping = np.array([40.0, 40.0, 6.0])
    a = np.zeros((6, 6))
    a[0:3, 3:6] = np.eye(3)
    a[3:6, 0:3] = np.diag(-stiffness / inertia)
    a[3:6, 3:6] = np.diag(-damping / inertia)
    b = np.zeros((6, 3))
    b[3, 1] = 20 * 0.35 / 3.2  # roll from lateral acceleration
    b[4, 0] = -20 * 0.35 / 3.2  # pitch from forward acceleration
    b[5, 2] = -0.2  # twist from angular acceleration
    return a, b


def _torso_corrector(backend: str, w_tilt: float) -> MpcCorrector:
    solver = SolverConfig(backend=backend, time_budget_s=1.0)
    config = MpcConfig(torso_model=True, w_tilt=w_tilt)
    return MpcCorrector(config, solver, Line(0.4), DRIVE, DT, torso=_torso_linearisation())


def test_torso_model_qp_matches_ipopt():
    """With torso tilt states, DAQP and OSQP still solve the same QP as CasADi + IPOPT."""
    c = _torso_corrector("daqp", 2e4)
    closed_loop(c, 8)
    prm = c.last_params
    assert np.abs(prm.torso_state).max() > 1e-4  # the start has tilted the torso
    u, ok = c.qp.ipopt_inputs(c.qp.ipopt_solver(), c.qp.pack_full(prm))
    assert ok
    for backend, tol in (("daqp", 1e-6), ("osqp", 1e-4)):
        solver = SolverConfig(backend=backend, osqp=OsqpSettings(eps_abs=1e-6, eps_rel=1e-6))
        sol = make_backend(c.qp, solver).solve(c.qp.pack(prm))
        np.testing.assert_allclose(sol.inputs, u, rtol=0, atol=tol)


def test_torso_weight_reduces_self_excited_tilt():
    """Penalising the tilt the robot's own accelerations excite makes that tilt smaller."""
    peaks = []
    for w_tilt in (0.0, 2e4):
        c = _torso_corrector("daqp", w_tilt)
        pose, vel = np.zeros(3), np.zeros(3)
        c.reset(pose)
        tilt = []
        for k in range(75):
            out = c.step(
                CorrectorInput(
                    t_s=k * DT,
                    pose=pose,
                    velocity=vel,
                    q_human=np.zeros(3),
                    human_active=np.zeros(3, bool),
                )
            )
            vel = out.cmd
            pose = pose + DT * vel
            tilt.append(np.abs(c.torso_state[:3]).max())
        peaks.append(max(tilt))
    assert peaks[0] > 1e-3
    assert peaks[1] < 0.8 * peaks[0]


@pytest.mark.parametrize(("step_s", "late"), [(0.016, True), (0.014, False)])
def test_late_solve_is_a_fallback(step_s, late):
    """A solve slower than the time budget (15 ms, read on a fake clock: each solve "takes"
    ``step_s``) is not used and the fallback runs; one within the budget is used."""
    solver = SolverConfig(backend="daqp", time_budget_s=0.015)
    clock = StepClock(step_s)
    c = MpcCorrector(MpcConfig(), solver, Line(0.3), DRIVE, DT, clock=clock)
    _poses, cmds, outs = closed_loop(c, 10)
    assert all(o.status == "solved" and o.solve_time_s == pytest.approx(step_s) for o in outs)
    if late:
        assert all(o.fallback == "brake" for o in outs)
        assert np.all(cmds == 0.0)  # braking from rest stays at rest
    else:
        assert all(o.fallback == "" for o in outs) and np.any(cmds[:, 0] > 0.0)
    assert clock.readings >= 20  # two readings per timed solve


class Moved:
    """``inner`` reference moved by the rigid motion: turn by ``phi`` then translate by ``d``."""

    duration_s = 60.0

    def __init__(self, inner, d, phi: float) -> None:
        self.inner, self.d, self.phi = inner, np.asarray(d, float), phi
        c, s = math.cos(phi), math.sin(phi)
        self.rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def pose(self, t):
        p = np.asarray(self.inner.pose(t)) @ self.rot.T
        return p + np.array([*self.d, self.phi])

    def velocity(self, t):
        return np.asarray(self.inner.velocity(t)) @ self.rot.T


def _pushed_loop(c: MpcCorrector, reference, ticks: int = 90):
    """Closed loop on a lagged kinematic base under a body-frame push on x, y and twist."""
    pose, vel = np.asarray(reference.pose(0.0), float).copy(), np.zeros(3)
    c.reset(pose)
    gain = -math.expm1(-DT / 0.03)
    cmds, refs = [], []
    for k in range(ticks):
        t = k * DT
        on = 0.4 <= t < 1.2
        q_body = np.array([0.25, -0.3, 0.5]) if on else np.zeros(3)
        c_, s_ = math.cos(pose[2]), math.sin(pose[2])
        q_world = np.array(
            [c_ * q_body[0] - s_ * q_body[1], s_ * q_body[0] + c_ * q_body[1], q_body[2]]
        )
        active = np.array([on, on and t >= 0.6, on])
        out = c.step(CorrectorInput(t, pose.copy(), vel.copy(), q_world, active))
        cmds.append(out.cmd.copy())
        refs.append(out.pose_ref.copy())
        vel = vel + gain * (out.cmd - vel)
        pose = pose + DT * vel
    return np.array(cmds), np.array(refs)


@settings(max_examples=6, deadline=None, derandomize=True)
@given(
    phi=st.floats(-math.pi, math.pi),
    dx=st.floats(-10.0, 10.0),
    dy=st.floats(-10.0, 10.0),
    backend=st.sampled_from(["osqp", "daqp"]),
)
def test_mpc_commands_turn_with_the_world(phi, dx, dy, backend):
    """Issue 11: the accepted offset and its prediction use the body-axis flags in the body
    frame, so moving the world by a rigid motion moves every command and corrected reference
    with it (to 1e-7 m/s, m: rounding through the QP, far below the 0.04 m the frame bug made)."""
    base = Circle(0.5, 0.8)
    cmd0, ref0 = _pushed_loop(corrector(backend, base), base)
    moved = Moved(base, (dx, dy), phi)
    cmd1, ref1 = _pushed_loop(corrector(backend, moved), moved)
    np.testing.assert_allclose(cmd1, cmd0 @ moved.rot.T, atol=1e-7)
    np.testing.assert_allclose(ref1[:, :2], ref0[:, :2] @ moved.rot[:2, :2].T + (dx, dy), atol=1e-7)
    np.testing.assert_allclose(ref1[:, 2], ref0[:, 2] + phi, atol=1e-7)


def test_reduced_speed_limit_holds():
    """In reduced-speed mode the body speed stays within the reduced limit (octagon inside it)."""
    c = corrector("daqp", Line(0.6), use_reduced_speed=True)
    _poses, cmds, outs = closed_loop(c, 150)
    speed = np.hypot(cmds[:, 0], cmds[:, 1])
    assert speed.max() <= 0.25 + 1e-6
    assert speed[-1] >= 0.25 * math.cos(math.pi / 8) - 1e-3  # and it goes as fast as allowed


def test_last_result_is_the_step_made_when_read():
    """``last_result`` (built on first read) reports the tick the step returned: the same command,
    status, iterations and fallback, the plan in use; one object per tick; None after a reset."""
    c = corrector("daqp", Line(0.4))
    first = 30
    c.fault_injector = force_failure(range(first, 40))
    _, _, outs = closed_loop(c, 45)
    res = c.last_result
    assert res is not None and res is c.last_result  # made once
    out = outs[-1]
    np.testing.assert_array_equal(res.cmd, out.cmd)
    assert (res.status, res.iterations, res.fallback) == (out.status, out.iterations, out.fallback)
    assert res.found and res.plan is c.last_plan and res.solve_time_s == out.solve_time_s
    assert res.cmd is not out.cmd  # its own copy
    c.reset(np.zeros(3))
    assert c.last_result is None
    for k in (first, first + 5):  # a failed tick: not found, the fallback named
        c.fault_injector = force_failure([k])
        _, _, outs = closed_loop(c, k + 1)
        res = c.last_result
        assert res is not None and not res.found and res.fallback == outs[-1].fallback != ""


class _Sleepy:
    """A backend wrapper whose solve waits ``wait_s`` off the CPU (as if preempted) first."""

    def __init__(self, inner, wait_s: float) -> None:
        self.inner, self.wait_s, self.name = inner, wait_s, inner.name

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def solve(self, *args, **kwargs):
        time.sleep(self.wait_s)
        return self.inner.solve(*args, **kwargs)

    def solve_step(self, *args, **kwargs):  # DAQP's native step (map, solve, tail in one call)
        time.sleep(self.wait_s)
        return self.inner.solve_step(*args, **kwargs)


@pytest.mark.parametrize("budget_clock", ["thread", "wall"])
def test_the_budget_clock_decides_whether_time_off_the_cpu_is_late(budget_clock: str) -> None:
    """``solver.budget_clock``: a solve that waits 0.6 s off the CPU (the system running other
    processes) against a 0.5 s budget is late on the wall clock, in time on the thread's CPU
    clock (the solve's own CPU time is ~0.1 ms; 0.5 s leaves a margin of thousands). The real
    clocks here, not the test suite's fake one: what is tested is which clock is read."""
    from dancempc import clock as clocks

    solver = SolverConfig(backend="daqp", time_budget_s=0.5, budget_clock=budget_clock)
    c = MpcCorrector(
        MpcConfig(horizon=10),
        solver,
        Line(0.3),
        DRIVE,
        DT,
        clock=clocks.CLOCKS[budget_clock],
    )
    c.backend = _Sleepy(c.backend, 0.6)  # type: ignore[assignment]
    _poses, _cmds, outs = closed_loop(c, 3)
    if budget_clock == "wall":
        assert all(o.solve_time_s >= 0.6 and o.fallback != "" for o in outs)
    else:
        assert all(o.solve_time_s < 0.5 and o.fallback == "" for o in outs)


def test_the_default_clock_is_the_configured_one_outside_the_test_seam() -> None:
    from dancempc import clock as clocks

    assert SolverConfig().budget_clock == "thread"
    with clocks.using_clock(lambda: clocks.StepClock(0.0)):  # the suite's seam wins inside
        assert isinstance(clocks.default_clock("wall"), clocks.StepClock)
    previous = clocks._factory
    clocks._factory = None  # outside every using_clock block (as in a simulation)
    try:
        assert clocks.default_clock("thread") is time.thread_time
        assert clocks.default_clock("wall") is time.perf_counter
        with pytest.raises(ValueError, match="unknown clock 'cpu'; allowed: wall, thread"):
            clocks.default_clock("cpu")
        c = MpcCorrector(
            MpcConfig(horizon=10), SolverConfig(budget_clock="wall"), Line(0.3), DRIVE, DT
        )
        assert c.clock is time.perf_counter
    finally:
        clocks._factory = previous
