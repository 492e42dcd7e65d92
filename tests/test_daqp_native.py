"""DAQP through its C API (``solver.daqp_call: native``) against ``daqp.Model`` (``python``).

Agreement with an independent implementation: the same DAQP calls through daqp's own Python
extension. Random strictly convex QPs with soft rows, warm-started over several updates of the
cost and the bounds (and of ``A``): the same exit flags and iterations, solutions to 1e-9. Then
the MPC's closed loop both ways, a failed solve and its reset, and the fallbacks when the
sources or a compiler are missing.
"""

from __future__ import annotations

import logging
import math
import platform
from collections.abc import Callable

import daqp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import DriveConfig, MpcConfig, SolverConfig
from dancempc.correctors.backends import daqp_native
from dancempc.correctors.backends.daqp_ import DaqpBackend
from dancempc.correctors.backends.daqp_native import NativeDaqp, native_unavailable
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.mpc import MpcCorrector
from dancempc.robot.drive import Drive

pytestmark = pytest.mark.skipif(
    native_unavailable() is not None, reason=f"DAQP native path: {native_unavailable()}"
)

X_TOL = 1e-9
"""Solution agreement [problem units, O(1)]: both are the same algorithm; only the compiler's
rounding (DAQP's flags allow reassociation) differs."""

DT = 0.02
DRIVE = Drive(DriveConfig())


def _problem(rng: np.random.Generator, n: int, m: int) -> dict[str, np.ndarray]:
    M = rng.normal(size=(n, n))
    H = np.ascontiguousarray(M @ M.T + n * np.eye(n))
    A = np.ascontiguousarray(rng.normal(size=(m, n)))
    x_feasible = rng.normal(size=n)  # the hard rows hold at x_feasible: the QP is feasible
    centre = A @ x_feasible + rng.uniform(-0.05, 0.05, size=m)
    half = rng.uniform(0.1, 2.0, size=m)
    sense = np.where(rng.random(m) < 0.5, 8, 0).astype(np.intc)
    return {
        "H": H,
        "A": A,
        "f": rng.normal(size=n) * 5.0,
        "bu": centre + half,
        "bl": centre - half,
        "sense": sense,
        "rho": rng.uniform(1e-4, 1e-1, size=m),
        "w": rng.uniform(0.0, 10.0, size=m),
    }


def _model(p: dict[str, np.ndarray]) -> daqp.Model:
    model = daqp.Model()
    model.setup(p["H"], p["f"].copy(), p["A"], p["bu"].copy(), p["bl"].copy(), p["sense"].copy())
    model.soft_weights(rho_l=p["rho"], rho_u=p["rho"], w_l=p["w"], w_u=p["w"])
    model.settings = {"iter_limit": 1000}
    return model


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 12),
    m=st.integers(1, 30),
    vary_A=st.booleans(),
)
def test_native_equals_daqp_model_over_warm_started_updates(
    seed: int, n: int, m: int, vary_A: bool
) -> None:
    rng = np.random.default_rng(seed)
    p = _problem(rng, n, m)
    model = _model(p)
    f, bu, bl, A = p["f"].copy(), p["bu"].copy(), p["bl"].copy(), p["A"].copy()
    native = NativeDaqp(p["H"], f, A, bu, bl, p["sense"].copy(), p["rho"], p["w"], 1000)
    half = 0.5 * (bu - bl)
    for _ in range(5):  # warm start: the active set carries over between the solves
        f[:] = f + rng.normal(size=n)
        if vary_A:
            A[:] = A + 0.1 * rng.normal(size=A.shape)
        centre = A @ rng.normal(size=n)  # a new feasible point
        bu[:] = centre + half
        bl[:] = centre - half
        if vary_A:
            model.update(f=f, A=A, bupper=bu, blower=bl)
        else:
            model.update(f=f, bupper=bu, blower=bl)
        x, _, flag, info = model.solve()
        n_flag, n_iter, _ = native.solve(update_A=vary_A)
        assert n_flag == flag
        assert n_iter == info["iterations"]
        if flag > 0:
            np.testing.assert_allclose(native.x, x, rtol=0.0, atol=X_TOL)


def test_native_rejects_arrays_it_cannot_read_in_place() -> None:
    p = _problem(np.random.default_rng(1), 3, 4)
    args = [p["H"], p["f"], p["A"], p["bu"], p["bl"], p["sense"], p["rho"], p["w"]]
    bad = list(args)
    bad[2] = np.asfortranarray(p["A"])  # not C-contiguous: DAQP would read it transposed
    with pytest.raises(ValueError, match="A must be a C-contiguous float64"):
        NativeDaqp(*bad, 100)
    bad = list(args)
    bad[5] = p["sense"].astype(np.int64)
    with pytest.raises(ValueError, match="sense must be a C-contiguous intc"):
        NativeDaqp(*bad, 100)
    bad = list(args)
    bad[3] = np.zeros(5)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        NativeDaqp(*bad, 100)


class _Circle:
    duration_s = 1e3

    def pose(self, t: float | np.ndarray) -> np.ndarray:
        a = 0.6 * np.asarray(t, dtype=float)
        return np.stack([0.6 * np.sin(a), 0.6 * (1.0 - np.cos(a)), 1.0 + a], axis=-1)

    def velocity(self, t: float | np.ndarray) -> np.ndarray:
        a = 0.6 * np.asarray(t, dtype=float)
        return np.stack([0.36 * np.cos(a), 0.36 * np.sin(a), 0.6 + 0.0 * a], axis=-1)


def _corrector(call: str, **mpc: object) -> MpcCorrector:
    return MpcCorrector(
        MpcConfig(horizon=12, **mpc),  # type: ignore[arg-type]
        SolverConfig(backend="daqp", time_budget_s=10.0, daqp_call=call),  # type: ignore[arg-type]
        _Circle(),
        DRIVE,
        DT,
    )


@pytest.mark.parametrize("heading", ["frozen", "plan"])  # plan: A changes every tick
def test_closed_loop_native_equals_python(heading: str) -> None:
    a = _corrector("python", heading_linearisation=heading)
    b = _corrector("native", heading_linearisation=heading)
    assert (a.backend.call, b.backend.call) == ("python", "native")  # type: ignore[attr-defined]
    lockstep(a, b, (0.0, 0.0, 1.0), 150, (0.6, 1.6), (0.5, -0.3, 0.4), 1e-10)


def lockstep(
    a: MpcCorrector,
    b: MpcCorrector,
    pose0: tuple[float, float, float],
    ticks: int,
    push_s: tuple[float, float],
    q_push: tuple[float, float, float],
    atol: float,
    each: Callable[[int], None] | None = None,
) -> None:
    """Two correctors on the same closed loop (a base reaching ``a``'s command with a 30 ms
    lag, a human velocity ``q_push`` over ``push_s``): every tick the same status and
    iterations and commands within ``atol``; no fallback. ``each(k)`` runs after tick ``k``."""
    pose, vel = np.array(pose0, dtype=float), np.zeros(3)
    a.reset(pose)
    b.reset(pose)
    gain = -math.expm1(-DT / 0.03)
    for k in range(ticks):
        t = k * DT
        push = push_s[0] <= t < push_s[1]
        inp = CorrectorInput(
            t_s=t,
            pose=pose.copy(),
            velocity=vel.copy(),
            q_human=np.array(q_push) if push else np.zeros(3),
            human_active=np.array([push] * 3),
        )
        out_a, out_b = a.step(inp), b.step(inp)
        assert out_a.status == out_b.status
        assert out_a.iterations == out_b.iterations
        np.testing.assert_allclose(out_b.cmd, out_a.cmd, rtol=0.0, atol=atol)
        vel = vel + gain * (out_a.cmd - vel)
        pose = pose + DT * vel
        if each is not None:
            each(k)
    assert a.n_fallbacks == b.n_fallbacks == 0


@pytest.mark.parametrize("call", ["python", "native"])
def test_refused_data_fail_the_solve_and_reset_the_workspace(call: str) -> None:
    """A hard row with l > u: DAQP refuses the update; no solve on the stale data, the
    workspace starts over (both ways of calling DAQP)."""
    corr = _corrector(call)
    backend = corr.backend
    assert isinstance(backend, DaqpBackend)
    form = backend.form
    hard = np.flatnonzero(~form.soft)
    assert hard.size, "the MPC has hard rows"
    form.evaluate(np.zeros(form.r.size))
    form.l[hard[0]], form.u[hard[0]] = 5.0, -5.0  # l > u: no point satisfies the row
    resets: list[int] = []
    original = backend.reset
    backend.reset = lambda: (resets.append(1), original())[1]  # type: ignore[method-assign]
    sol = backend.solve(form.r.copy(), evaluated=True)
    assert not sol.found and np.isnan(sol.z).all()
    assert sol.status.name in ("INFEASIBLE", "ERROR"), sol.status
    assert resets == [1]
    form.evaluate(np.zeros(form.r.size))  # sane data again: the fresh workspace solves
    assert backend.solve(form.r.copy(), evaluated=True).found


def test_auto_falls_back_to_daqp_model_without_sources(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setenv(daqp_native.DAQP_SOURCES_ENV, str(tmp_path))
    reason = native_unavailable()
    assert reason is not None and str(tmp_path) in reason and "fetch" in reason
    with caplog.at_level(logging.INFO, logger="dancempc.correctors.backends.daqp_"):
        corr = _corrector("auto")
    assert corr.backend.call == "python"  # type: ignore[attr-defined]
    assert "daqp.Model" in caplog.text and str(tmp_path) in caplog.text
    with pytest.raises(RuntimeError, match="daqp_call 'native' is unavailable"):
        _corrector("native")


def test_auto_falls_back_without_a_compiler(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CC", "/nonexistent/cc")
    monkeypatch.setattr(daqp_native, "_compiler", lambda: None)
    assert native_unavailable() == "no C compiler (set $CC or install cc)"
    assert DaqpBackend._resolve_call("auto") == "python"
    assert DaqpBackend._resolve_call("python") == "python"


def test_fetch_is_a_no_op_when_the_sources_are_there(tmp_path: object) -> None:
    from pathlib import Path

    csrc = Path(str(tmp_path)) / "daqp" / "csrc"
    (csrc / "include").mkdir(parents=True)
    (csrc / "include" / "api.h").write_text("/* present */")
    assert daqp_native.fetch_sources(csrc) == csrc  # no download attempted (no network here)


def test_an_unwritable_cache_falls_back_everywhere(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object
) -> None:
    """A cache path that cannot be a directory (a file): nothing can be built there, so ``auto``
    runs the NumPy tick map and daqp.Model (and says so), and ``native`` raises, naming it."""
    from pathlib import Path

    blocker = Path(str(tmp_path)) / "not-a-directory"
    blocker.write_text("")
    monkeypatch.setenv("DANCEMPC_JIT_DIR", str(blocker / "jit"))
    corr = _corrector("auto")
    assert corr._tick_map is None
    assert corr.backend.call == "python"  # type: ignore[attr-defined]
    with pytest.raises(RuntimeError, match="cannot build the DAQP library"):
        MpcCorrector(
            MpcConfig(horizon=12),
            SolverConfig(backend="daqp", daqp_call="native", tick_map="numpy"),
            _Circle(),
            DRIVE,
            DT,
        )


def test_the_cli_says_why_the_native_library_cannot_be_built(
    monkeypatch: pytest.MonkeyPatch, tmp_path: object, capsys: pytest.CaptureFixture[str]
) -> None:
    """``dancempc daqp-sources check`` without sources: exit 1, the reason on stderr."""
    from dancempc import cli

    monkeypatch.setenv(daqp_native.DAQP_SOURCES_ENV, str(tmp_path))
    assert cli.main(["daqp-sources", "check"]) == 1
    err = capsys.readouterr().err
    assert "daqp-sources check" in err and str(tmp_path) in err and "fetch" in err


def _stems(monkeypatch: pytest.MonkeyPatch, refuse_host: bool = False) -> list[str]:
    """The library names ``native_library`` asks for (nothing compiled): the ones it built."""
    asked: list[str] = []

    def fake_build(stem: str, arguments: object, what: str) -> object:
        from pathlib import Path

        flags = arguments(Path("."))  # type: ignore[operator]
        if refuse_host and "-march=native" in flags:
            raise RuntimeError("compiling failed: unrecognized '-march=native'")
        asked.append(stem)
        return Path(stem)

    monkeypatch.setattr(daqp_native, "build_library", fake_build)
    daqp_native.native_library()
    return asked


def test_the_library_for_this_cpu_is_named_by_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    """A cache shared by machines never loads a library built for another CPU's instructions."""
    assert platform.machine() in daqp_native._host_cpu()
    monkeypatch.setattr(daqp_native, "_host_cpu", lambda: "cpu a")
    a = _stems(monkeypatch)
    monkeypatch.setattr(daqp_native, "_host_cpu", lambda: "cpu b")
    b = _stems(monkeypatch)
    assert len(a) == len(b) == 1 and a != b


def test_a_compiler_refusing_the_cpu_flag_builds_the_portable_library(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(daqp_native, "_host_cpu", lambda: "cpu a")
    with caplog.at_level(logging.INFO, logger="dancempc.correctors.backends.daqp_native"):
        a = _stems(monkeypatch, refuse_host=True)
    monkeypatch.setattr(daqp_native, "_host_cpu", lambda: "cpu b")
    b = _stems(monkeypatch, refuse_host=True)
    assert len(a) == 1 and a == b  # built without the flag: the same for every CPU
    assert "without -march=native" in caplog.text


def _torso() -> tuple[np.ndarray, np.ndarray]:
    """A spring-mounted torso's tilt per axis (6 states), driven by the base's acceleration."""
    a = np.zeros((6, 6))
    a[0:3, 3:6] = np.eye(3)
    a[3:6, 0:3] = np.diag([-120.0, -120.0, -130.0])
    a[3:6, 3:6] = np.diag([-12.0, -12.0, -10.0])
    b = np.zeros((6, 3))
    b[3, 1], b[4, 0], b[5, 2] = 2.2, -2.2, -0.2
    return a, b


def _pair(native_step: bool, torso: bool, iter_limit: int = 1000, **mpc: object) -> MpcCorrector:
    return MpcCorrector(
        MpcConfig(horizon=12, torso_model=torso, **mpc),  # type: ignore[arg-type]
        SolverConfig(
            backend="daqp",
            time_budget_s=10.0,
            daqp_call="native",
            native_step=native_step,
            daqp_iter_limit=iter_limit,
        ),
        _Circle(),
        DRIVE,
        DT,
        torso=_torso() if torso else None,
    )


STEP_CASES = {
    "default": {},
    "torso and partner": {"torso": True, "w_force": 0.002},
    "measured velocity": {"velocity_state": "measured"},
    "paper offset": {"offset_model": "paper"},
}


@pytest.mark.parametrize("case", list(STEP_CASES))
def test_the_native_step_is_the_three_calls_bit_for_bit(case: str) -> None:
    """The tick map, DAQP and the step tail in one C call give the very bytes of the three
    calls from Python (tolerance 0): commands, references, statuses, iterations, fallbacks,
    the applied input, the guard's ratios and the corrector's state, over a closed loop with
    random pushes, a partner objective, NaN human velocities, NaN odometry (no solve) and
    wheel-limit clipping."""
    opts = dict(STEP_CASES[case])
    torso = bool(opts.pop("torso", False))
    offset_model = str(opts.pop("offset_model", "mpc"))
    pair = []
    for native_step in (False, True):
        c = _pair(native_step, torso, **opts)
        if offset_model == "paper":
            c = MpcCorrector(
                c.config,
                c.solver_config,
                c.reference,
                DRIVE,
                DT,
                torso=_torso() if torso else None,
                offset_model="paper",
            )
        pair.append(c)
    a, b = pair
    assert a._native_step is None and b._native_step is not None
    rng = np.random.default_rng(7)
    pose = np.array([0.1, -0.2, 2.5])
    vel = np.zeros(3)
    for c in pair:
        c.reset(pose)
    gain = -math.expm1(-DT / 0.03)
    for k in range(240):
        t = k * DT
        push = rng.random() < 0.4
        q_human = rng.normal(0.0, 0.6, 3) if push else np.zeros(3)
        if k % 37 == 5:
            q_human[rng.integers(3)] = math.nan
        if k % 60 == 30:  # a hard shove: the wheel guard clips
            q_human = np.array([3.0, -3.0, 4.0])
        odometry = pose.copy()
        if k % 53 == 20:
            odometry[rng.integers(3)] = math.nan
        if opts.get("w_force") and k % 11 == 0:
            partner = (rng.normal(0.0, 0.1, 2), rng.normal(0.0, 0.3, 2), 150.0)
            for c in pair:
                c.set_partner(*partner)
        inp = CorrectorInput(
            t_s=t,
            pose=odometry,
            velocity=vel.copy(),
            q_human=q_human,
            human_active=rng.random(3) < 0.6,
        )
        out_a, out_b = a.step(inp), b.step(inp)
        assert out_b.cmd.tobytes() == out_a.cmd.tobytes(), k
        assert out_b.pose_ref.tobytes() == out_a.pose_ref.tobytes(), k
        assert (out_b.status, out_b.iterations, out_b.fallback) == (
            out_a.status,
            out_a.iterations,
            out_a.fallback,
        ), k
        ra, rb = a.last_result, b.last_result
        assert ra is not None and rb is not None
        assert rb.u.tobytes() == ra.u.tobytes(), k
        assert (rb.clipped, rb.wheel_speed_ratio_max, rb.wheel_accel_ratio_max) == (
            ra.clipped,
            ra.wheel_speed_ratio_max,
            ra.wheel_accel_ratio_max,
        ), k
        for name in ("offset", "cmd_prev", "wheel_prev", "u_prev", "torso_state"):
            assert getattr(b, name).tobytes() == getattr(a, name).tobytes(), (k, name)
        vel = vel + gain * (out_a.cmd - vel)
        pose = pose + DT * vel
    assert a.n_fallbacks == b.n_fallbacks


def test_the_native_step_is_not_used_where_it_does_not_apply() -> None:
    """Not with A changing every tick (heading plan or reference), not when switched off, not
    with daqp.Model; and a fault injector takes the three calls (it replaces the solution)."""
    for heading in ("plan", "reference"):
        assert _pair(True, False, heading_linearisation=heading)._native_step is None
    assert _pair(False, False)._native_step is None
    python = MpcCorrector(
        MpcConfig(horizon=12),
        SolverConfig(backend="daqp", time_budget_s=10.0, daqp_call="python"),
        _Circle(),
        DRIVE,
        DT,
    )
    assert python._native_step is None
    c = _pair(True, False)
    assert c._native_step is not None
    seen: list[int] = []

    def inject(tick: int, solution: object) -> None:
        seen.append(tick)
        return None

    c.fault_injector = inject  # type: ignore[assignment]
    c.reset(np.zeros(3))
    calls: list[int] = []
    run = c._native_step.run
    c._native_step.run = lambda: (calls.append(1), run())[1]  # type: ignore[method-assign]
    for k in range(3):
        c.step(CorrectorInput(k * DT, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, bool)))
    assert seen == [0, 1, 2] and calls == []
    c.fault_injector = None
    c.step(CorrectorInput(3 * DT, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, bool)))
    assert calls == [1]


def test_a_failed_native_step_resets_the_workspace_like_the_three_calls() -> None:
    """One DAQP iteration per solve: some ticks stop at the limit (MAX_ITER keeps the warm
    start), the fallbacks run; both paths take the same ones, bit for bit."""
    a, b = (_pair(flag, False, iter_limit=1) for flag in (False, True))
    pose = np.array([0.0, 0.0, 0.3])
    for c in (a, b):
        c.reset(pose)
    statuses = set()
    for k in range(60):
        inp = CorrectorInput(
            k * DT, pose, np.zeros(3), np.array([0.8, 0.0, 0.0]), np.array([k > 10, 0, 0], bool)
        )
        out_a, out_b = a.step(inp), b.step(inp)
        assert out_b.cmd.tobytes() == out_a.cmd.tobytes(), k
        assert (out_b.status, out_b.fallback) == (out_a.status, out_a.fallback), k
        statuses.add(out_a.status.name)
    assert "MAX_ITER" in statuses, statuses


def test_a_native_step_that_cannot_be_made_leaves_the_three_calls(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """Arrays the C code cannot read in place (or a library without the entry point): the
    corrector says so and steps with the three calls, to the same commands."""
    from dancempc.correctors import tickmap

    def refuse(self: object) -> None:
        raise ValueError("dancempc_tick_map: its arrays must be C-contiguous float64")

    monkeypatch.setattr(tickmap.TickMap, "c_call", refuse)
    with caplog.at_level(logging.INFO, logger="dancempc.correctors.backends.daqp_"):
        c = _pair(True, False)
    assert c._native_step is None and "three calls" in caplog.text
    monkeypatch.undo()
    ref = _pair(True, False)
    assert ref._native_step is not None
    pose = np.array([0.0, 0.0, 0.4])
    for x in (c, ref):
        x.reset(pose)
    for k in range(30):
        inp = CorrectorInput(
            k * DT, pose, np.zeros(3), np.array([0.4, 0.1, 0.0]), np.array([k > 5, k > 5, 0], bool)
        )
        assert c.step(inp).cmd.tobytes() == ref.step(inp).cmd.tobytes(), k


def test_a_failed_tick_map_in_the_native_step_is_a_failed_tick_with_the_offset_updated() -> None:
    """If the generated map returned an error (it cannot; the C code checks), nothing is solved:
    the tick fails (ERROR, the corrector's fallback) and the offset is updated in NumPy, as the
    NumPy path updates it."""
    from dancempc.correctors.status import SolverStatus

    c = _pair(True, False)
    step = c._native_step
    assert step is not None
    run = step.run
    fail_at = {8, 9}
    tick = [0]

    def failing() -> tuple[int, int, bool]:
        if tick[0] in fail_at:
            step.map_failed = True
            return -200, 0, False
        return run()

    step.run = failing  # type: ignore[method-assign]
    numpy_path = MpcCorrector(
        MpcConfig(horizon=12),
        SolverConfig(backend="daqp", time_budget_s=10.0, tick_map="numpy"),
        _Circle(),
        DRIVE,
        DT,
    )
    pose = np.array([0.2, 0.1, 0.7])
    for x in (c, numpy_path):
        x.reset(pose)
    for k in range(12):
        tick[0] = k
        inp = CorrectorInput(
            k * DT, pose, np.zeros(3), np.array([0.3, -0.2, 0.1]), np.array([True, k % 2, 0], bool)
        )
        out, expected = c.step(inp), numpy_path.step(inp)
        np.testing.assert_allclose(c.offset, numpy_path.offset, rtol=0, atol=1e-12)
        if k in fail_at:
            assert out.status == SolverStatus.ERROR and out.fallback != "", k
            np.testing.assert_allclose(out.pose_ref, expected.pose_ref, rtol=0, atol=1e-12)
        else:
            assert out.fallback == "", k
