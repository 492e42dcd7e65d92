"""Plant throughput: plant steps per second of wall time (median of 5 runs).

Each run simulates a 6 s experiment at the plant rate (1 kHz) the way the closed-loop runner
drives it: one ``plant.step`` per control tick (50 Hz) with a moving world-frame command (a
dance-like curve, heading turning) and a 30 N push from behind for 2 s, IMU at 200 Hz. The
plants' runs are interleaved (one run of each in turn), so that their ratio does not depend on
which plant ran in one of this machine's fast minutes.

    .venv/bin/python benchmarks/plant_throughput.py                 # pinocchio, semi-implicit
    .venv/bin/python benchmarks/plant_throughput.py --plant all     # + rk4 and the linear plant
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

from dancempc.config import load_dict

TARGET_STEPS_PER_S = 20_000


def _config(kind: str, integrator: str):
    return load_dict(
        {
            "name": "plant_throughput",
            "reference": {"routine": [{"step": "CCL", "duration_s": 6.0}]},
            "plant": {"kind": kind, "pinocchio": {"integrator": integrator}},
        }
    )


def _make(kind: str, integrator: str, seed: int):
    config = _config(kind, integrator)
    rng = np.random.default_rng(seed)
    if kind == "linear":
        from dancempc.robot.linear import LinearPlant

        return config, LinearPlant(config, rng)
    from dancempc.robot.pinocchio_plant import PinocchioPlant

    return config, PinocchioPlant(config, rng)


def one_run(kind: str, integrator: str, seconds: float, seed: int) -> tuple[float, float, int]:
    """Simulate ``seconds``; return (wall time [s], process CPU time [s], plant steps)."""
    config, plant = _make(kind, integrator, seed)
    dt = config.dt_s
    ticks = round(seconds / dt)
    plant.reset(np.zeros(3))
    zero = np.zeros(3)
    push = np.array([30.0, 0.0, 0.0])
    t0 = time.perf_counter()
    c0 = time.process_time()
    for k in range(ticks):
        t = k * dt
        cmd = np.array([0.25 * math.sin(0.8 * t), 0.2 * math.sin(0.5 * t), 0.4 * math.sin(1.1 * t)])
        plant.step(cmd, push if 1.5 <= t < 3.5 else zero, dt)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    return wall, cpu, round(ticks * dt * config.plant.rate_hz)


def main() -> None:
    from threadpoolctl import threadpool_limits

    import dancempc.robot.linear
    import dancempc.robot.pinocchio_plant  # noqa: F401 - every BLAS loaded before the limit

    with threadpool_limits(limits=1):
        _main()


def _main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=["pinocchio", "rk4", "linear", "all"],
                        default="pinocchio")  # fmt: skip
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=6.0, help="simulated time per run [s]")
    parser.add_argument("--json-out", default=None, help="also write the results to this file")
    args = parser.parse_args()
    results: dict[str, dict[str, float]] = {}
    cases = {
        "pinocchio": [("pinocchio", "semi_implicit")],
        "rk4": [("pinocchio", "rk4")],
        "linear": [("linear", "semi_implicit")],
        "all": [("pinocchio", "semi_implicit"), ("pinocchio", "rk4"), ("linear", "semi_implicit")],
    }[args.plant]
    for kind, integrator in cases:
        one_run(kind, integrator, 0.2, 0)  # warm-up (imports, first calls)
    # the cases' runs interleaved (run 0 of each, then run 1, ...): this machine's speed drifts
    # within minutes, and the ratio of two plants must not depend on which ran in a fast minute
    timings: dict[tuple[str, str], list[tuple[float, float, int]]] = {c: [] for c in cases}
    for run in range(args.runs):
        for case in cases:
            timings[case].append(one_run(*case, args.seconds, run))
    for kind, integrator in cases:
        rates = [steps / wall for wall, _, steps in timings[(kind, integrator)]]
        cpu_rates = [steps / cpu for _, cpu, steps in timings[(kind, integrator)]]
        walls = [wall for wall, _, _ in timings[(kind, integrator)]]
        label = kind if kind == "linear" else f"{kind} ({integrator})"
        median = statistics.median(rates)
        results[label] = {
            "steps_per_s": median,
            "steps_per_cpu_s": statistics.median(cpu_rates),
            "wall_s": statistics.median(walls),
            "runs": args.runs,
        }
        verdict = ""
        if kind != "linear":
            verdict = f"  [target >= {TARGET_STEPS_PER_S:,}: "
            verdict += ("met" if median >= TARGET_STEPS_PER_S else "NOT met") + "]"
        print(
            f"{label:26s} {median:8,.0f} plant steps/s wall (median of {args.runs}; "
            f"min {min(rates):,.0f}, max {max(rates):,.0f}), "
            f"{statistics.median(cpu_rates):,.0f} per CPU second; "
            f"{args.seconds:g} s at 1 kHz in {statistics.median(walls):.3f} s{verdict}"
        )
    pin, lin = results.get("pinocchio (semi_implicit)"), results.get("linear")
    if pin and lin:
        print(
            f"linear / pinocchio: {lin['steps_per_s'] / pin['steps_per_s']:.2f}x wall, "
            f"{lin['steps_per_cpu_s'] / pin['steps_per_cpu_s']:.2f}x per CPU second (goal >= 5x)"
        )
    if args.json_out:
        with open(args.json_out, "w") as handle:
            json.dump(results, handle, indent=2)


if __name__ == "__main__":
    main()
