"""Time the MPC tick (update + solve, as the corrector runs it) for every backend and horizon.

Each (backend, N) runs its own closed loop: a circle reference with a human push, a base that
follows the command with a 30 ms lag. The reference is dancempc's own spline
(:class:`~dancempc.reference.Reference` through the circle sampled every 0.1 s), as in every
run: the corrector reads the horizon's window from it in one call (a plain object with ``pose``
and ``velocity`` methods would cost the step ~20-40 us more). At every tick the same QP (same
parameter vector) is also solved by CasADi + IPOPT (``nlpsol`` on the same symbolic problem,
tol 1e-10), timed, and its first input taken as the exact answer.

``median_us``/``p99_us`` time the backend's update + solve (``QpSolution.solve_time_s``; for
daqp's native step, ``solver.native_step``, the one C call that also evaluates the tick map and
the step tail),
``step_median_us``/``step_p99_us`` the whole ``MpcCorrector.step()`` (wall clock, GC on), and
``build_s`` the construction of the corrector (QP forms built, not loaded from their disk
cache; solver set-up, warm-up solve; the tick map's compiled library already in its cache),
``cached_build_s`` the same with the forms loaded from the cache (what every later process pays,
:mod:`dancempc.correctors.formcache`), ``first_build_s`` the process's first one (which
compiles the tick map when the cache does not have it: once per problem structure).
``tick_map`` is how the corrector evaluated its per-tick arithmetic (``--tick-map``),
``polish_call`` how the OSQP backend ran its certified polish (``native``: C, ``python``: NumPy;
``solver.osqp.polish_call``).
``iter_*`` are the backend's iterations per tick (``QpSolution.iterations``: OSQP's ADMM
iterations, 0 when the certified polish solved the tick from the last active set; DAQP's
active-set iterations): median, p99, max, the first tick's and the most in the ticks around the
push's release (2.5 s). They do not depend on the machine's speed or load.

    .venv/bin/python benchmarks/mpc_step.py                # table
    .venv/bin/python benchmarks/mpc_step.py --json         # only {"backend": {"N": {...}}}
    .venv/bin/python benchmarks/mpc_step.py --json-out FILE --backends daqp,osqp
    .venv/bin/python benchmarks/mpc_step.py --horizons 25 --backends daqp,osqp --ticks 300
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import os
import sys
import time
from collections.abc import Iterator
from typing import Any, get_args
from unittest import mock

import numpy as np
from _out import write_json

from dancempc.config import DaqpCall, DriveConfig, MpcConfig, OsqpSettings, SolverConfig
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.formcache import CACHE_ENV
from dancempc.correctors.mpc import MpcCorrector
from dancempc.correctors.registry import BACKEND_NAMES
from dancempc.correctors.tickmap import TICK_MAP_MODES
from dancempc.reference import Reference
from dancempc.robot.drive import Drive

BACKENDS = BACKEND_NAMES


class Circle:
    """A circle of radius r [m] driven at angular rate w [rad/s], heading along the tangent."""

    def __init__(self, radius_m: float = 0.6, rate_radps: float = 0.6) -> None:
        self.r, self.w, self.duration_s = radius_m, rate_radps, 1e3

    def pose(self, t: Any) -> np.ndarray:
        a = self.w * np.asarray(t, dtype=float)
        return np.stack([self.r * np.sin(a), self.r * (1.0 - np.cos(a)), a], axis=-1)

    def velocity(self, t: Any) -> np.ndarray:
        a = self.w * np.asarray(t, dtype=float)
        rw = self.r * self.w
        return np.stack([rw * np.cos(a), rw * np.sin(a), self.w + 0.0 * a], axis=-1)


def circle_reference(duration_s: float = 60.0) -> Reference:
    """:class:`Circle` as dancempc's spline reference (waypoints every 0.1 s)."""
    circle = Circle()
    times = np.arange(0.0, duration_s + 1e-9, 0.1)
    return Reference(circle.pose(times), times, np.array([duration_s]), 0.5)


class Recorder:
    """Wraps a backend; keeps each tick's parameter vector and solution."""

    def __init__(self, backend: Any) -> None:
        self.backend = backend
        self.name = backend.name
        self.calls: list[tuple[np.ndarray, Any]] = []

    def reset(self) -> None:
        self.backend.reset()

    def solve(self, p: np.ndarray, **kwargs: Any) -> Any:
        sol = self.backend.solve(p, **kwargs)
        self.calls.append((p.copy(), sol))
        return sol

    def solve_step(self, step: Any) -> Any:
        """DAQP's native step (tick map, solve, tail in one call): its tick map wrote ``r``."""
        sol, tail_done = self.backend.solve_step(step)
        self.calls.append((self.backend.form.r.copy(), sol))
        return sol, tail_done


def closed_loop(corrector: MpcCorrector, ticks: int, dt: float) -> list[float]:
    """Run the corrector against a lagged base with a push from 1 s to 2.5 s; step times [s]."""
    pose = np.zeros(3)
    vel = np.zeros(3)
    corrector.reset(pose)
    gain = -math.expm1(-dt / 0.03)
    step_s = []
    for k in range(ticks):
        t = k * dt
        push = 1.0 <= t < 2.5
        q_h = np.array([0.5, 0.3, 0.4]) if push else np.zeros(3)
        inp = CorrectorInput(
            t_s=t,
            pose=pose.copy(),
            velocity=vel.copy(),
            q_human=q_h,
            human_active=np.array([push, push, push]),
        )
        t0 = time.perf_counter()
        out = corrector.step(inp)
        step_s.append(time.perf_counter() - t0)
        vel = vel + gain * (out.cmd - vel)
        pose = pose + dt * vel
    return step_s


def measure(
    backend: str,
    horizon: int,
    ticks: int,
    osqp: OsqpSettings,
    heading: str = "auto",
    tick_map: str = "auto",
    daqp_call: str = "auto",
) -> dict[str, Any]:
    dt = 0.02
    drive = Drive(DriveConfig())
    config = MpcConfig(horizon=horizon, heading_linearisation=heading)  # type: ignore[arg-type]
    solver = SolverConfig(
        backend=backend,  # type: ignore[arg-type]
        osqp=osqp,
        time_budget_s=1.0,
        tick_map=tick_map,  # type: ignore[arg-type]
        daqp_call=daqp_call,  # type: ignore[arg-type]
    )
    t_build = time.perf_counter()
    ref = circle_reference(ticks * dt + 5.0)
    MpcCorrector(config, solver, ref, drive, dt)  # the first build compiles
    first_build_s = time.perf_counter() - t_build
    # the build itself, not a load of the stored forms (the disk cache off in the block)
    with mock.patch.dict(os.environ, {CACHE_ENV: "0"}):
        t_build = time.perf_counter()
        corrector = MpcCorrector(config, solver, ref, drive, dt)
        build_s = time.perf_counter() - t_build
    t_build = time.perf_counter()
    MpcCorrector(config, solver, ref, drive, dt)  # the forms from the disk cache
    cached_build_s = time.perf_counter() - t_build
    recorder = Recorder(corrector.backend)
    corrector.backend = recorder  # type: ignore[assignment]
    step_s = closed_loop(corrector, ticks, dt)
    recorder.calls = recorder.calls[-ticks:]  # not the warm-up solve
    steps = np.asarray(step_s) * 1e6
    qp = corrector.qp
    ipopt = qp.ipopt_solver()
    n_p = qp.n_p
    times, ipopt_times, du = [], [], []
    for r, sol in recorder.calls:
        p_full = _full_from_reduced(qp, r, n_p)
        t0 = time.perf_counter()
        u_exact, ok = qp.ipopt_inputs(ipopt, p_full)
        ipopt_times.append(time.perf_counter() - t0)
        times.append(sol.solve_time_s)
        if sol.found and ok:
            du.append(float(np.max(np.abs(sol.inputs[0] - u_exact[0]))))
        else:
            du.append(math.inf)
    t = np.asarray(times) * 1e6
    ti = np.asarray(ipopt_times) * 1e6
    # solver iterations per tick (deterministic): the first tick and the push's release (2.5 s)
    iters = np.array([sol.iterations for _, sol in recorder.calls], dtype=float)
    release = int(round(2.5 / dt))
    at_release = iters[max(release - 1, 0) : release + 3]  # empty if the run is shorter
    return {
        "median_us": float(np.median(t)),
        "p99_us": float(np.percentile(t, 99)),
        "du_max": float(np.max(du)),
        "ipopt_median_us": float(np.median(ti)),
        "ratio": float(np.median(ti) / np.median(t)),
        "step_median_us": float(np.median(steps)),
        "step_p99_us": float(np.percentile(steps, 99)),
        "build_s": float(build_s),
        "first_build_s": float(first_build_s),
        "cached_build_s": float(cached_build_s),
        "tick_map": "numpy" if corrector._tick_map is None else corrector._tick_map.mode,
        "daqp_call": getattr(recorder.backend, "call", ""),
        # solver.daqp_shift: DAQP on the QP moved to its unconstrained minimum (docs/mpc.md)
        "daqp_shifted": bool(getattr(getattr(recorder.backend, "_native", None), "shift", None)),
        "polish_call": str(getattr(recorder.backend, "polish_call", "")),
        "fallbacks": float(corrector.n_fallbacks),
        "ticks": float(ticks),
        "heading": corrector.heading,
        "iter_median": float(np.median(iters)),
        "iter_p99": float(np.percentile(iters, 99)),
        "iter_max": float(np.max(iters)),
        "iter_first": float(iters[0]),
        "iter_release_max": float(np.max(at_release)) if at_release.size else float("nan"),
        "ticks_iterating": float(np.count_nonzero(iters)),
    }


def calibration_us(ticks: int = 300) -> float:
    """Median DAQP tick on the DESIGN section 8 problem class (32 us on its reference machine).

    A planar double integrator (6 states, 3 inputs, dt = 0.02 s), N = 25, box limits on the
    velocity (general rows of the condensed QP) and the acceleration (simple bounds), a moving
    reference; ``daqp.Model`` set up once; timed: updating ``f`` and the bounds, and solving.
    It says how fast this machine is against the one that measured section 8.
    """
    import daqp

    N, dt, v_max, a_max = 25, 0.02, 0.6, 1.5
    # per axis: p_k = p0 + k dt v0 + sum_j dt^2 (k - j - 1/2) u_j ;  v_k = v0 + dt sum_{j<k} u_j
    k = np.arange(1, N + 1)[:, None]
    j = np.arange(N)[None, :]
    Gp = np.where(j < k, dt * dt * (k - j - 0.5), 0.0)
    Gv = np.where(j < k, dt, 0.0)
    wp, wv, wu = 40.0, 4.0, 0.05
    H1 = 2 * (wp * Gp.T @ Gp + wv * Gv.T @ Gv + wu * np.eye(N))
    H = np.kron(np.eye(3), H1)
    A = np.kron(np.eye(3), Gv)
    model = daqp.Model()
    ref = Circle()
    x = np.zeros(6)
    bu = np.concatenate([np.full(3 * N, a_max), np.zeros(3 * N)])
    bl = -bu.copy()
    model.setup(H, np.zeros(3 * N), A, bu, bl)
    times = []
    for tick in range(ticks):
        t = tick * dt
        pr = ref.pose(t + dt * np.arange(1, N + 1))
        vr = ref.velocity(t + dt * np.arange(1, N + 1))
        f = np.empty(3 * N)
        for ax in range(3):
            p_free = x[ax] + dt * np.arange(1, N + 1) * x[3 + ax]
            f[ax * N : (ax + 1) * N] = 2 * (
                wp * Gp.T @ (p_free - pr[:, ax]) + wv * Gv.T @ (x[3 + ax] - vr[:, ax])
            )
            bu[3 * N + ax * N : 3 * N + (ax + 1) * N] = v_max - x[3 + ax]
            bl[3 * N + ax * N : 3 * N + (ax + 1) * N] = -v_max - x[3 + ax]
        t0 = time.perf_counter()
        model.update(f=f, bupper=bu, blower=bl)
        u, _, flag, _ = model.solve()
        times.append(time.perf_counter() - t0)
        u0 = np.array([u[0], u[N], u[2 * N]])
        x[:3] += dt * x[3:] + 0.5 * dt * dt * u0
        x[3:] += dt * u0
    return float(np.median(times) * 1e6)


def _full_from_reduced(qp: Any, r: np.ndarray, n_p: int) -> np.ndarray:
    """The full parameter vector P with kappa = 1 and v_human = v_tgt (the same QP)."""
    N = qp.N
    x0 = r[:6]
    pose_ref = r[6 : 6 + 3 * N]
    v_tgt = r[6 + 3 * N : 6 + 6 * N]
    rest = r[6 + 6 * N :]
    return np.concatenate([x0, pose_ref, np.zeros(3 * N), v_tgt, np.ones(3), rest])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default=",".join(BACKENDS))
    parser.add_argument("--horizons", default="10,25,50,100")
    parser.add_argument("--ticks", type=int, default=250)
    parser.add_argument(
        "--conic-ticks",
        type=int,
        default=40,
        help="ticks for the casadi-* backends (comparison only; they are slow)",
    )
    parser.add_argument(
        "--heading",
        default="auto",
        choices=["auto", "plan", "frozen"],
        help="heading linearisation (auto: the backend's default, see docs/mpc.md)",
    )
    parser.add_argument(
        "--tick-map",
        default="auto",
        choices=TICK_MAP_MODES,
        help="solver.tick_map (daqp: the per-tick arithmetic; see dancempc.correctors.tickmap)",
    )
    parser.add_argument(
        "--daqp-call",
        default="auto",
        choices=get_args(DaqpCall),
        help="solver.daqp_call (see dancempc.correctors.backends.daqp_native)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--json-out", default=None, help="also write the JSON to this file")
    args = parser.parse_args()
    if args.json:
        with _stdout_silenced():
            results = run(args, quiet=True)
        print(json.dumps(results, indent=2))
    else:
        results = run(args, quiet=False)
    if args.json_out:
        write_json(args.json_out, results)


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    """File descriptor 1 to /dev/null meanwhile: solvers' C banners (qpOASES's) go there."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        libc.fflush(None)  # C stdio buffers, before fd 1 is the terminal again
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def run(args: argparse.Namespace, quiet: bool) -> dict[str, dict[str, dict[str, Any]]]:
    """Measure every (backend, horizon) of ``args``; print a table row each unless ``quiet``."""
    osqp = OsqpSettings()
    if not quiet:
        print(
            f"calibration: the DESIGN section 8 DAQP problem takes {calibration_us():.1f} us "
            "per tick here (32 us on the machine of section 8)",
            flush=True,
        )
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for backend in args.backends.split(","):
        for horizon in (int(h) for h in args.horizons.split(",")):
            ticks = args.conic_ticks if backend.startswith("casadi-") else args.ticks
            res = measure(
                backend, horizon, ticks, osqp, args.heading, args.tick_map, args.daqp_call
            )
            results.setdefault(backend, {})[str(horizon)] = res
            if not quiet:
                print(
                    f"{backend:15s} N={horizon:3d} [{res['heading']}, {res['tick_map']}"
                    f"{', ' + res['daqp_call'] if res['daqp_call'] else ''}"
                    f"{', shifted' if res['daqp_shifted'] else ''}"
                    f"{', polish ' + res['polish_call'] if res['polish_call'] else ''}]"
                    f" solve {res['median_us']:8.1f} / {res['p99_us']:8.1f} us"
                    f"  step {res['step_median_us']:8.1f} / {res['step_p99_us']:8.1f} us"
                    f"  build {res['build_s']:5.2f} s (first {res['first_build_s']:5.2f} s,"
                    f" cached forms {res['cached_build_s']:5.2f} s)"
                    f"  du_max {res['du_max']:.1e}"
                    f"  ipopt {res['ipopt_median_us']:9.1f} us  ratio {res['ratio']:6.1f}"
                    f"  fallbacks {int(res['fallbacks'])}  ticks {int(res['ticks'])}"
                    f"  iterations median {res['iter_median']:.0f} p99 {res['iter_p99']:.0f}"
                    f" max {res['iter_max']:.0f} first {res['iter_first']:.0f}"
                    f" release {res['iter_release_max']:.0f}"
                    f" ({int(res['ticks_iterating'])} ticks with any)",
                    flush=True,
                )
    return results


if __name__ == "__main__":
    main()
