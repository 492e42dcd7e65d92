"""The MPC's per-tick arithmetic as one CasADi call (``solver.tick_map``) against the NumPy path.

Agreement with an independent implementation: for random states and inputs, in every structural
variant (heading frozen / plan / reference, offset model mpc / paper, with and without a decay, a
partner objective, a floor), the tick map's full and reduced parameters and the QP data it writes
equal those of ``MpcCorrector._params`` + ``MpcQp.pack`` + the form's own update to 1e-12. Then
the closed loop (compiled vs NumPy), the compile cache, and the fallbacks without a compiler.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import jit
from dancempc.config import DriveConfig, MpcConfig, OsqpSettings, SolverConfig
from dancempc.correctors.backends.daqp_native import DAQP_SOURCES_ENV
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.formcache import cache_directory
from dancempc.correctors.mpc import MpcCorrector
from dancempc.correctors.tickmap import StepTail, TickMap
from dancempc.robot.drive import Drive, rotation_world_to_body

DT = 0.02
DRIVE = Drive(DriveConfig())
TOL = 1e-12
"""Absolute tolerance on parameters and QP data (they are O(1..100); rounding is ~1e-15)."""


class Wave:
    """A wavy path whose heading winds past +-pi (so the heading wrap is exercised)."""

    duration_s = 60.0

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack([0.4 * t, 0.3 * np.sin(1.3 * t), 3.0 + 1.1 * t], axis=-1)

    def velocity(self, t: float | np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        return np.stack([0.4 + 0.0 * t, 0.39 * np.cos(1.3 * t), 1.1 + 0.0 * t], axis=-1)


VARIANTS = {
    "frozen": {},
    "plan": {"heading_linearisation": "plan"},
    "reference": {"heading_linearisation": "reference"},
    "no_decay": {"recovery_time_constant_s": 0.0},
    "partner": {"w_force": 2e-4},
    "floor": {"floor": (-3.0, 3.0, -2.0, 2.0)},
    "horizon_7": {"horizon": 7},
    "torso": {"torso_model": True, "w_tilt": 5.0},
}

_TORSO = (
    np.block([[np.zeros((3, 3)), np.eye(3)], [-40.0 * np.eye(3), -3.0 * np.eye(3)]]),
    np.vstack([np.zeros((3, 3)), np.array([[0.0, 2.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 0.0, 1.0]])]),
)
"""A continuous torso model (roll, pitch, twist and rates; input the body acceleration)."""


def corrector(
    variant: str, offset_model: str = "mpc", mode: str = "numpy", backend: str = "daqp"
) -> MpcCorrector:
    config = MpcConfig(**VARIANTS[variant])  # type: ignore[arg-type]
    solver = SolverConfig(backend=backend, time_budget_s=10.0, tick_map=mode)  # type: ignore[arg-type]
    torso = _TORSO if variant == "torso" else None
    return MpcCorrector(config, solver, Wave(), DRIVE, DT, offset_model=offset_model, torso=torso)


def _state(c: MpcCorrector, rng: np.random.Generator) -> tuple[float, CorrectorInput, np.ndarray]:
    """Random corrector state and tick input; returns (t, input, kappa)."""
    t = float(rng.uniform(0.0, 20.0))
    pose = np.array([rng.normal(0, 2), rng.normal(0, 2), rng.uniform(-9.0, 9.0)])
    c.offset = rng.normal(0.0, 0.2, 3)
    c.cmd_prev = rng.normal(0.0, 0.3, 3)
    c.wheel_prev = rng.normal(0.0, 5.0, DRIVE.n_wheels)
    c.u_prev = rng.normal(0.0, 1.0, 3)
    c.reduced_speed = bool(rng.integers(2))
    c.torso_state = rng.normal(0.0, 0.05, c.torso_state.size)
    if rng.integers(2):
        c.set_partner(rng.normal(0, 0.1, 2), rng.normal(0, 0.3, 2), float(rng.uniform(0, 900)))
    else:
        c.set_partner(None)
    active = rng.integers(2, size=3).astype(bool)
    inp = CorrectorInput(
        t_s=t,
        pose=pose,
        velocity=rng.normal(0.0, 0.3, 3),
        q_human=rng.normal(0.0, 0.4, 3),
        human_active=active,
    )
    return t, inp, np.where(active, c.config.k1, 0.0)


def _compare(c: MpcCorrector, tm: TickMap, seed: int) -> None:
    rng = np.random.default_rng(seed)
    t, inp, kappa = _state(c, rng)
    if c.heading == "plan" and rng.integers(2):  # a plan of a tick before, some ticks old
        c._tick_map = None
        c.step(inp)
        c._plan_age = int(rng.integers(0, 3))
    pose = np.asarray(inp.pose, dtype=float)
    rot = rotation_world_to_body(float(pose[2]))
    ref_pose, ref_vel = c._reference(t)
    # the map updates the offset itself: NumPy's update, then the parameters of the result
    before = c.offset.copy()
    q_human = np.asarray(inp.q_human)
    c._update_offset(kappa, q_human, ref_vel[0], rot)
    after = c.offset.copy()
    prm = c._params(t, pose, inp, kappa, q_human, ref_pose, ref_vel, rot)
    c.offset = before
    form = tm.form
    r = c.qp.pack(prm)
    form.evaluate(r)
    expected = {k: getattr(form, k).copy() for k in ("q", "l", "u", "A_nz")}
    full = c.qp.pack_full(prm)
    c._tick_map = tm
    got = c._evaluate_tick_map(pose, inp, kappa, q_human, ref_pose, ref_vel)
    np.testing.assert_allclose(tm.offset_out[0:3], after, rtol=0, atol=TOL)
    np.testing.assert_allclose(tm.offset_out[3:6], ref_pose[0] + after, rtol=0, atol=TOL)
    np.testing.assert_allclose(tm.P, full, rtol=0, atol=TOL)
    np.testing.assert_allclose(form.r, r, rtol=0, atol=TOL)
    for key, value in expected.items():
        np.testing.assert_allclose(getattr(form, key), value, rtol=TOL, atol=TOL, err_msg=key)
    np.testing.assert_allclose(got.x0, prm.x0, rtol=0, atol=TOL)
    np.testing.assert_allclose(got.pose_ref, prm.pose_ref, rtol=0, atol=TOL)
    decoded = c.last_params
    assert decoded is not None
    np.testing.assert_allclose(c.qp.pack_full(decoded), full, rtol=0, atol=TOL)


_MAPS: dict[tuple[str, str], tuple[MpcCorrector, TickMap]] = {}


def _casadi_map(variant: str, offset_model: str) -> tuple[MpcCorrector, TickMap]:
    key = (variant, offset_model)
    if key not in _MAPS:
        c = corrector(variant, offset_model)
        tm = TickMap(
            c.qp,
            c.backend.form,  # type: ignore[attr-defined]
            dt_s=DT,
            decay=None if c._decay is None else c._decay[:, 0],
            tau_s=c.config.recovery_time_constant_s,
            offset_model=offset_model,
            partner=c.config.w_force > 0.0,
            mode="casadi",
        )
        _MAPS[key] = (c, tm)
    return _MAPS[key]


@settings(max_examples=60, deadline=None)
@given(
    variant=st.sampled_from(sorted(VARIANTS)),
    offset_model=st.sampled_from(["mpc", "paper"]),
    seed=st.integers(0, 2**31 - 1),
)
def test_tick_map_equals_numpy_path(variant: str, offset_model: str, seed: int) -> None:
    c, tm = _casadi_map(variant, offset_model)
    _compare(c, tm, seed)


def test_compiled_tick_map_equals_numpy_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    if jit._compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("DANCEMPC_JIT_DIR", str(tmp_path))
    monkeypatch.setenv(DAQP_SOURCES_ENV, str(tmp_path / "none"))  # only the tick map builds
    c = corrector("horizon_7", mode="compiled")
    assert c._tick_map is not None and c._tick_map.mode == "compiled"
    for seed in range(20):
        _compare(c, c._tick_map, seed)
    libs = sorted(p.name.split("_")[1] for p in tmp_path.glob("*.so"))
    # the form's affine map (correctors/affine.c), the tick map and the step's tail, nothing
    # half-written
    assert libs == ["affine", "step", "tick"]
    # no compiler's temporary directory left (qp/ is the form cache's, tests/test_formcache.py)
    assert not [p for p in tmp_path.iterdir() if p.is_dir() and p != cache_directory()]


def test_compiled_library_is_cached_and_shared(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A second corrector of the same structure (other weights, period) loads the library."""
    if jit._compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("DANCEMPC_JIT_DIR", str(tmp_path))
    monkeypatch.setenv(DAQP_SOURCES_ENV, str(tmp_path / "none"))  # only the tick map builds
    corrector("horizon_7", mode="compiled")

    def no_compiler(*args: object, **kwargs: object) -> None:
        raise AssertionError("compiled again")

    monkeypatch.setattr(jit.subprocess, "run", no_compiler)
    config = MpcConfig(horizon=7, w_position=123.0, recovery_time_constant_s=0.9)
    solver = SolverConfig(backend="daqp", time_budget_s=10.0, tick_map="compiled")
    c = MpcCorrector(config, solver, Wave(), DRIVE, 0.01)
    assert c._tick_map is not None
    for seed in range(5):
        _compare(c, c._tick_map, seed)


def test_without_a_compiler(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(jit, "_compiler", lambda: None)
    with pytest.raises(RuntimeError, match="no C compiler"):
        corrector("horizon_7", mode="compiled")
    with caplog.at_level(logging.INFO, logger="dancempc.correctors.mpc"):
        c = corrector("horizon_7", mode="auto")
    assert c._tick_map is None and "NumPy" in caplog.text
    assert corrector("horizon_7", mode="casadi")._tick_map is not None  # needs no compiler


def test_compile_failure_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DANCEMPC_JIT_DIR", str(tmp_path))
    monkeypatch.setenv(DAQP_SOURCES_ENV, str(tmp_path / "none"))  # only the tick map builds
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    with pytest.raises(RuntimeError, match="compiling dancempc_tick_map failed"):
        corrector("horizon_7", mode="compiled")
    assert [p for p in tmp_path.iterdir() if p != cache_directory()] == []  # qp/: the form cache


@pytest.mark.parametrize(
    ("variant", "backend"),
    [("frozen", "daqp"), ("plan", "daqp"), ("partner", "daqp"), ("torso", "daqp"),
     ("frozen", "osqp"), ("partner", "osqp")],
)  # fmt: skip
def test_closed_loop_agrees(variant: str, backend: str) -> None:
    """Tick map vs NumPy in closed loop (a push on and off): commands within 1e-9 m/s. With
    OSQP the map ends at the parameter vector (OSQP updates its own forms)."""
    mode = "compiled" if jit._compiler() is not None else "casadi"
    runs = []
    for m in ("numpy", mode):
        c = corrector(variant, mode=m, backend=backend)
        assert (c._tick_map is None) == (m == "numpy")
        pose, vel = np.zeros(3), np.zeros(3)
        c.reset(pose)
        cmds = []
        for k in range(150):
            t = k * DT
            push = 0.6 <= t < 1.8
            if variant == "partner":
                c.set_partner(np.array([0.05, -0.02]), np.array([0.2, 0.0]), 400.0)
            inp = CorrectorInput(
                t_s=t,
                pose=pose.copy(),
                velocity=vel.copy(),
                q_human=np.array([0.3, -0.2, 0.4]) if push else np.zeros(3),
                human_active=np.array([push, push, False]),
            )
            out = c.step(inp)
            cmds.append(out.cmd)
            vel = vel + 0.5 * (out.cmd - vel)
            pose = pose + DT * vel
        assert c.n_fallbacks == 0
        runs.append(np.array(cmds))
    # DAQP is exact: the paths agree to rounding. OSQP falls back to ADMM (eps 1e-5) on some
    # ticks, and its answer there moves by ~1e-4 m/s for ANY 1e-15 change of its input (a
    # random 1e-15 relative perturbation of the NumPy path's own vector does the same), so it
    # is compared at its own tolerance.
    atol = 1e-9 if backend == "daqp" else 1e-3
    np.testing.assert_allclose(runs[1], runs[0], rtol=0, atol=atol)


def test_auto_compiles_for_every_backend() -> None:
    """OSQP too: the map ends at the data of the hard form, which OSQP solves first every tick
    (the soft form updates itself from the parameters on the ticks that need it)."""
    if jit._compiler() is None:
        pytest.skip("no C compiler")
    for mode in ("auto", "casadi"):
        c = corrector("horizon_7", mode=mode, backend="osqp")
        assert c._tick_map is not None
        assert c._tick_map.mode == ("compiled" if mode == "auto" else "casadi")
        hard = c.backend._hard  # type: ignore[attr-defined]
        assert c._tick_map.form is hard.form is c.backend.form  # type: ignore[attr-defined]
    soft_only = OsqpSettings(hard_first=False)
    solver = SolverConfig(backend="osqp", time_budget_s=10.0, tick_map="casadi", osqp=soft_only)
    c = MpcCorrector(MpcConfig(horizon=7), solver, Wave(), DRIVE, 0.01)
    assert c._tick_map is not None and c._tick_map.form is None  # the soft QP only: R


def test_unpack_full_round_trip() -> None:
    c = corrector("floor")
    rng = np.random.default_rng(3)
    t, inp, kappa = _state(c, rng)
    pose = np.asarray(inp.pose, dtype=float)
    ref_pose, ref_vel = c._reference(t)
    rot = rotation_world_to_body(float(pose[2]))
    prm = c._params(t, pose, inp, kappa, np.asarray(inp.q_human), ref_pose, ref_vel, rot)
    full = c.qp.pack_full(prm)
    np.testing.assert_array_equal(c.qp.pack_full(c.qp.unpack_full(full)), full)


def test_tick_map_rejects_unknown_mode() -> None:
    c = corrector("horizon_7")
    with pytest.raises(ValueError, match="'compiled' or 'casadi'"):
        TickMap(c.qp, c.backend.form, DT, None, 0.0, "mpc", False, mode="jit")  # type: ignore[attr-defined]
    with pytest.raises(ValueError):
        SolverConfig(tick_map="fast")  # type: ignore[arg-type]


_TAILS: dict[int, tuple[StepTail, tuple[np.ndarray, np.ndarray]]] = {}


def _tail(n_torso: int) -> tuple[StepTail, tuple[np.ndarray, np.ndarray]]:
    if n_torso not in _TAILS:
        rng = np.random.default_rng(n_torso)
        torso = (rng.normal(0, 0.3, (n_torso, n_torso)), rng.normal(0, 0.3, (n_torso, 3)))
        c = corrector("horizon_7")
        tail = StepTail(
            c._J, c._J_pinv, c._w_max, c._a_step, DT, torso if n_torso else None, mode="casadi"
        )
        _TAILS[n_torso] = (tail, torso)
    return _TAILS[n_torso]


@settings(max_examples=80, deadline=None)
@given(
    n_torso=st.sampled_from([0, 6]),
    seed=st.integers(0, 2**31 - 1),
    scale=st.sampled_from([0.01, 1.0, 30.0]),  # inside the limits, near them, far beyond
)
def test_step_tail_equals_numpy_guard(n_torso: int, seed: int, scale: float) -> None:
    """The tail's command, guard, ratios and torso state against the corrector's NumPy code."""
    tail, (a_d, b_d) = _tail(n_torso)
    c = corrector("horizon_7")
    rng = np.random.default_rng(seed)
    u0 = rng.normal(0.0, scale, 3)
    v0h = rng.normal(0.0, 0.3, 3)
    theta = float(rng.uniform(-7.0, 7.0))
    c.wheel_prev = rng.uniform(-c._w_max, c._w_max, DRIVE.n_wheels)  # a guarded command
    cmd_prev = rng.normal(0.0, 0.3, 3)
    torso = rng.normal(0.0, 0.1, n_torso)
    rot = rotation_world_to_body(theta)
    cmd = rot.T @ (v0h + DT * u0)
    wheel, clipped = c._guard(cmd, rot)
    cmd_out = rot.T @ (c._J_pinv @ wheel)
    u = (cmd_out - cmd_prev) / DT
    nw = DRIVE.n_wheels
    tail.raw[:] = np.concatenate([u0, v0h, [theta], c.wheel_prev, cmd_prev, torso])
    tail.evaluate()
    np.testing.assert_allclose(tail.wheel, wheel, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tail.cmd, cmd_out, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tail.u, u, rtol=0, atol=1e-9)  # (cmd - prev) / dt: 50x
    assert bool(tail.ratios[0]) == clipped
    np.testing.assert_allclose(tail.ratios[1], np.abs(wheel).max() / c._w_max, rtol=1e-12)
    accel = np.abs(wheel - c.wheel_prev).max() / c._a_step
    np.testing.assert_allclose(tail.ratios[2], accel, rtol=1e-12)
    assert tail.ratios[1] <= 1.0 + 1e-9 and tail.ratios[2] <= 1.0 + 1e-9  # the guard's promise
    if n_torso:
        np.testing.assert_allclose(tail.torso, a_d @ torso + b_d @ (rot @ u), rtol=0, atol=1e-9)
    assert nw == tail.n_wheels
