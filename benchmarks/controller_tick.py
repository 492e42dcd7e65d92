"""Time the whole controller tick: one tick's IMU samples through the estimator, then intent, MPC
and safety (``Controller.observe`` for each sample + ``Controller.tick``), as on a robot.

The experiment (default ``experiments/ccl_push.yaml``, MPC mode) runs in closed loop on its
plant; only the controller's part of each tick is on the clock (``plant.step`` is not). The
MPC's own ``step()`` is timed inside the same ticks, so the table says where the time goes.
``solver.time_budget_s`` is raised to 1 s so that a preempted solve (a loaded machine) does not
change the closed loop. ``median_us``/``p99_us`` are wall clock, ``cpu_median_us``/``cpu_p99_us``
the thread's CPU time of the same ticks (a loaded machine's preemption is not in it).
``build`` says what ran: ``pure Python`` or the dancempc modules loaded as compiled extensions
(``compiled_modules``); ``budget_clock`` the clock the MPC reads twice a tick (``thread``, the
default, is a system call each time; ``--budget-clock wall`` shows what those calls cost).

    .venv/bin/python benchmarks/controller_tick.py                       # daqp, N = 25
    .venv/bin/python benchmarks/controller_tick.py --backend osqp --json-out FILE
    .venv/bin/python benchmarks/controller_tick.py --json                # only the JSON
    .venv/bin/python benchmarks/controller_tick.py --budget-clock wall   # solver.budget_clock
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np
from _out import write_json

from dancempc import config as cfg
from dancempc.correctors.tickmap import TICK_MAP_MODES
from dancempc.human import make_human
from dancempc.simulate import make_plant

_ZERO = np.zeros(3)


def compiled_modules() -> list[str]:
    """The dancempc modules loaded now from compiled extensions (not ``.py`` sources)."""
    import sys

    return sorted(
        name
        for name, module in list(sys.modules.items())
        if (name == "dancempc" or name.startswith("dancempc."))
        and not str(getattr(module, "__file__", "") or "").endswith(".py")
        and getattr(module, "__file__", None) is not None
    )


class _Timed:
    """Wraps a corrector; keeps the wall time of each ``step`` [s]."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.times: list[float] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def step(self, inp: Any) -> Any:
        t0 = time.perf_counter()
        out = self.inner.step(inp)
        self.times.append(time.perf_counter() - t0)
        return out


# (label, attribute path on the Controller, method): the pieces of a tick, timed in a separate run
PARTS: tuple[tuple[str, str, str], ...] = (
    ("IMU samples, compiled (flush)", "_samples", "flush"),
    ("estimator, samples (Python)", "_estimator", "update_values"),
    ("stuck-IMU detector, samples", "_stuck", "observe_values"),
    ("stuck-IMU detector, tick", "_stuck", "tick"),
    ("tick front (C): dead-band to admittance", "_front", "step_views"),
    ("force map (12)", "_force_map", "force_body"),
    ("state judgement", "_gate", "update"),
    ("admittance (13)", "_admittance", "step"),
    ("MpcCorrector.step()", "corrector", "step"),
    ("safety supervisor", "_supervisor", "step_values"),
    ("safety supervisor (reference)", "_supervisor", "step"),
)
"""With ``control.compiled`` the samples are buffered by ``Controller.observe`` and run in C by
one ``flush`` at the tick's start (the estimator's and the detector's per-sample Python then runs
only for samples that need a flag), and the tick front (the self-motion model, relative angles
to the human velocity) is one C call: the force map, the state judgement and the admittance then
do not run. With following off the tick is ``Controller._tick_front``: the supervisor judges a
quiet tick by ``step_values`` (``safety supervisor``), any other by ``step`` (``(reference)``,
inside the first's time)."""


# (label, attribute path on the MPC corrector, method): the pieces of MpcCorrector.step()
MPC_PARTS: tuple[tuple[str, str, str], ...] = (
    ("reference window", "", "_reference"),
    ("offset update", "", "_update_offset"),
    ("tick map, its input", "", "_fill_tick_map"),
    ("tick map, evaluate", "_tick_map", "evaluate"),
    ("backend.solve (DAQP call, result)", "backend", "solve"),
    ("step tail (command, guard)", "_tail", "evaluate"),
    ("native step: map, DAQP, tail (C)", "_native_step", "run"),
)
"""With DAQP's native step (``solver.native_step``) the map, the solve and the tail are one C
call: the offset update, the map's evaluation, ``backend.solve`` and the tail's evaluation then
do not run (they are left out of the table)."""


def _wrap(obj: Any, name: str, sink: list[float]) -> None:
    inner = getattr(obj, name)

    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        out = inner(*args, **kwargs)
        sink.append(time.perf_counter() - t0)
        return out

    setattr(obj, name, timed)


def _calibrated(
    experiment: str,
    backend: str,
    horizon: int,
    wrap: Any = None,
    tick_map: str = "auto",
    budget_clock: str | None = None,
    compiled: str = "auto",
) -> tuple[Any, Any, Any, Any]:
    """``(config, plant, controller, human)``, the controller calibrated on the still plant;
    ``wrap(controller)`` runs before calibration (to put timers on its parts)."""
    from dancempc.controller import Controller  # issue 12: the tick as one object

    config = cfg.load(experiment).with_updates(
        {
            "corrector.mode": "mpc",
            "solver.backend": backend,
            "solver.time_budget_s": 1.0,
            "corrector.mpc.horizon": horizon,
            "solver.tick_map": tick_map,
            "control.compiled": compiled,
        }
        | ({"solver.budget_clock": budget_clock} if budget_clock else {})
    )
    plant = make_plant(config, np.random.default_rng(config.seed))
    ctl = Controller(config, plant)
    if wrap is not None:
        wrap(ctl)
    human = make_human(config.human, ctl.reference)
    plant.reset(ctl.reference.start_pose)
    for _ in range(100_000):
        if ctl.calibrate(plant.step(_ZERO, _ZERO, config.dt_s)):
            break
    return config, plant, ctl, human


def parts(
    experiment: str,
    backend: str,
    horizon: int,
    tick_map: str = "auto",
    budget_clock: str | None = None,
    compiled: str = "auto",
) -> tuple[dict[str, float], dict[str, float]]:
    """Where a tick's time goes: per-tick median of each piece [us] (a run of its own, since
    the timers add ~0.3 us per call); ``other`` is the rest of the tick (the tick's own
    arithmetic, the reference look-ups, the record, the wheel ratios, the following design).
    Second, the same for the pieces of ``MpcCorrector.step()`` (:data:`MPC_PARTS`; ``step's own
    Python`` is the rest of the step, their timers included)."""
    config, plant, ctl, human = _calibrated(
        experiment, backend, horizon, tick_map=tick_map, budget_clock=budget_clock,
        compiled=compiled,
    )  # fmt: skip
    dt, reference = config.dt_s, ctl.reference
    sinks: dict[str, list[float]] = {label: [] for label, _, _ in PARTS}
    mpc_sinks: dict[str, list[float]] = {}
    for label, attr, method in MPC_PARTS:  # before the step's own timer: inside it
        owner = getattr(ctl.corrector, attr) if attr else ctl.corrector
        if owner is not None and hasattr(owner, method):
            mpc_sinks[label] = []
            _wrap(owner, method, mpc_sinks[label])
    for label, attr, method in PARTS:
        if getattr(ctl, attr, None) is None:  # (no compiled sample path)
            del sinks[label]
            continue
        _wrap(getattr(ctl, attr), method, sinks[label])
    per_tick: dict[str, list[float]] = {label: [] for label in sinks}
    per_tick["other"] = []
    mpc_tick: dict[str, list[float]] = {label: [] for label in mpc_sinks}
    mpc_tick["step's own Python"] = []
    step_label = "MpcCorrector.step()"
    samples: list[Any] = []
    for k in range(int(round(reference.duration_s / dt))):
        t = k * dt
        state = plant.state
        marks = {label: len(v) for label, v in sinks.items()}
        mpc_marks = {label: len(v) for label, v in mpc_sinks.items()}
        t0 = time.perf_counter()
        for sample in samples:
            ctl.observe(sample)
        command = ctl.tick(t, state)
        total = time.perf_counter() - t0
        accounted = 0.0
        for label, values in sinks.items():
            spent = sum(values[marks[label] :])
            per_tick[label].append(spent)
            accounted += spent
        per_tick["other"].append(total - accounted)
        in_step = 0.0
        for label, values in mpc_sinks.items():
            spent = sum(values[mpc_marks[label] :])
            mpc_tick[label].append(spent)
            in_step += spent
        mpc_tick["step's own Python"].append(per_tick[step_label][-1] - in_step)
        samples = plant.step(command.velocity_world, human.force_body(t, state), dt)
    medians = {label: float(np.median(v) * 1e6) for label, v in per_tick.items()}
    mpc_medians = {label: float(np.median(v) * 1e6) for label, v in mpc_tick.items() if any(v)}
    return medians, mpc_medians


def measure(
    experiment: str,
    backend: str,
    horizon: int,
    tick_map: str = "auto",
    budget_clock: str | None = None,
    compiled: str = "auto",
) -> dict[str, Any]:
    """One closed-loop run; per-tick controller times [us] and the MPC step's share."""
    timers: list[_Timed] = []

    def wrap(ctl: Any) -> None:
        timers.append(_Timed(ctl.corrector))
        ctl.corrector = timers[0]

    config, plant, ctl, human = _calibrated(
        experiment, backend, horizon, wrap, tick_map, budget_clock, compiled
    )
    timed, dt, reference = timers[0], config.dt_s, ctl.reference
    n_ticks = int(round(reference.duration_s / dt))
    tick_s, observe_s, cpu_ns = [], [], []
    samples: list[Any] = []
    for k in range(n_ticks):
        t = k * dt
        state = plant.state
        c0 = time.thread_time_ns()
        t0 = time.perf_counter()
        for sample in samples:
            ctl.observe(sample)
        t1 = time.perf_counter()
        command = ctl.tick(t, state)
        t2 = time.perf_counter()
        cpu_ns.append(time.thread_time_ns() - c0)
        tick_s.append(t2 - t0)
        observe_s.append(t1 - t0)
        samples = plant.step(command.velocity_world, human.force_body(t, state), dt)
    tick = np.asarray(tick_s) * 1e6
    step = np.asarray(timed.times) * 1e6
    return {
        "median_us": float(np.median(tick)),
        "p99_us": float(np.percentile(tick, 99)),
        "max_us": float(np.max(tick)),
        "cpu_median_us": float(np.median(cpu_ns) * 1e-3),
        "cpu_p99_us": float(np.percentile(cpu_ns, 99) * 1e-3),
        "observe_median_us": float(np.median(np.asarray(observe_s) * 1e6)),
        "mpc_step_median_us": float(np.median(step)),
        "mpc_step_p99_us": float(np.percentile(step, 99)),
        "ticks": n_ticks,
        "backend": backend,
        "horizon": horizon,
        "tick_map": tick_map,
        "budget_clock": config.solver.budget_clock,
        "compiled": compiled,
        "compiled_paths": [
            name for name in ("_samples", "_front") if getattr(ctl, name, None) is not None
        ],
        "experiment": config.name,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default="experiments/ccl_push.yaml")
    parser.add_argument("--backend", default="daqp", choices=["daqp", "osqp"])
    parser.add_argument("--horizon", type=int, default=25)
    parser.add_argument("--repeats", type=int, default=3, help="runs; the median run is kept")
    parser.add_argument(
        "--tick-map",
        default="auto",
        choices=TICK_MAP_MODES,
        help="solver.tick_map (daqp: the MPC's per-tick arithmetic)",
    )
    parser.add_argument(
        "--budget-clock",
        default=None,
        choices=["thread", "wall"],
        help="solver.budget_clock (default: the experiment's)",
    )
    parser.add_argument(
        "--compiled",
        default="auto",
        choices=["auto", "compiled", "python"],
        help="control.compiled (the sample path and the tick front in C)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON only")
    parser.add_argument("--json-out", default=None, help="also write the JSON to this file")
    args = parser.parse_args()
    runs = [
        measure(
            args.experiment,
            args.backend,
            args.horizon,
            args.tick_map,
            args.budget_clock,
            args.compiled,
        )
        for _ in range(args.repeats)
    ]
    runs.sort(key=lambda r: r["median_us"])
    result = dict(runs[len(runs) // 2])
    result["run_medians_us"] = [r["median_us"] for r in runs]
    compiled = compiled_modules()
    result["build"] = "compiled" if compiled else "pure Python"
    result["compiled_modules"] = compiled
    result["parts_median_us"], result["mpc_parts_median_us"] = parts(
        args.experiment, args.backend, args.horizon, args.tick_map, args.budget_clock,
        args.compiled,
    )  # fmt: skip
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"controller tick ({result['experiment']}, {args.backend}, N = {args.horizon},"
            f" tick map {args.tick_map}, {result['build']}, control.compiled {args.compiled}"
            f" ({', '.join(result['compiled_paths']) or 'none'}), budget clock"
            f" {result['budget_clock']}):"
            f" median {result['median_us']:.1f} us, p99 {result['p99_us']:.1f} us"
            f" (max {result['max_us']:.0f} us) over {result['ticks']} ticks"
            f" (thread CPU time: median {result['cpu_median_us']:.1f} us,"
            f" p99 {result['cpu_p99_us']:.1f} us);"
            f" of which IMU samples {result['observe_median_us']:.1f} us,"
            f" MPC step {result['mpc_step_median_us']:.1f} us (medians);"
            f" run medians {', '.join(f'{m:.1f}' for m in result['run_medians_us'])} us"
        )
        print("where a tick's time goes (per-tick medians, a separate run with timers):")
        for label, us in result["parts_median_us"].items():
            print(f"  {label:40s} {us:8.1f} us")
        print("where MpcCorrector.step()'s time goes (same run):")
        for label, us in result["mpc_parts_median_us"].items():
            print(f"  {label:36s} {us:8.1f} us")
    if args.json_out:
        write_json(args.json_out, result)


if __name__ == "__main__":
    main()
