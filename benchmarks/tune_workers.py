"""Trials per minute of `dancempc tune` with 1 and with 2 workers, on the same trials.

Each measurement runs the real command (`dancempc tune SPEC --workers W --trials N`) on a fresh
study into which the same N parameter sets were enqueued beforehand (the default, then N - 1 drawn
by a seeded random sampler), so 1 and 2 workers evaluate identical trials and only parallelism
differs. The rate is N over the span from the first trial's start to the last one's end (the
study's own timestamps: process start-up and the final report are excluded; the command's whole
wall time is printed too). The worker counts alternate order between repeats; the load average
is printed with every measurement because the machine may be shared.

    .venv/bin/python benchmarks/tune_workers.py [--spec experiments/tune_mpc.yaml] [--trials 12]
        [--repeat 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _points(problem, n: int, seed: int) -> list[dict]:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    return [study.ask(problem.distributions).params for _ in range(n)]


def measure(spec: Path, workers: int, points: list[dict], n: int) -> dict:
    import optuna

    from dancempc import tune
    from dancempc.tune.storage import close_storage, open_storage, open_study

    problem = tune.prepare(tune.load_spec(spec))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "tune"
        storage = open_storage(tune.default_storage(out))
        study, _ = open_study(problem, storage)  # creates it; enqueues the default
        for params in points:
            study.enqueue_trial(params)
        close_storage(storage)
        load = os.getloadavg()[0]
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "dancempc.cli", "tune", str(spec), "--out", str(out),
             "--workers", str(workers), "--trials", str(n)],
            check=True, capture_output=True,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        storage = open_storage(tune.default_storage(out))
        study = optuna.load_study(study_name=problem.spec.name, storage=storage)
        trials = [t for t in study.get_trials() if t.state.name == "COMPLETE"]
        span = max(t.datetime_complete for t in trials) - min(t.datetime_start for t in trials)
        close_storage(storage)
    return {
        "workers": workers,
        "trials": len(trials),
        "span_s": span.total_seconds(),
        "trials_per_min": 60.0 * len(trials) / span.total_seconds(),
        "wall_s": wall,
        "load_before": load,
        "load_after": os.getloadavg()[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--spec", default=str(REPO / "experiments" / "tune_mpc.yaml"))
    parser.add_argument("--trials", type=int, default=12)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    from dancempc import tune

    spec = Path(args.spec).resolve()
    problem = tune.prepare(tune.load_spec(spec))
    points = _points(problem, args.trials - 1, args.seed)
    rows = []
    for r in range(args.repeat):
        for workers in (1, 2) if r % 2 == 0 else (2, 1):
            row = measure(spec, workers, points, args.trials)
            rows.append(row)
            if not args.json:
                print(
                    f"workers {workers}: {row['trials']} trials in {row['span_s']:.1f} s = "
                    f"{row['trials_per_min']:.2f} trials/min (command {row['wall_s']:.1f} s; "
                    f"load average {row['load_before']:.1f} -> {row['load_after']:.1f})",
                    flush=True,
                )
    rate = {w: [r["trials_per_min"] for r in rows if r["workers"] == w] for w in (1, 2)}
    ratios = [b / a for a, b in zip(rate[1], rate[2], strict=True)]
    result = {
        "median_trials_per_min_1": statistics.median(rate[1]),
        "median_trials_per_min_2": statistics.median(rate[2]),
        "speedup_median": statistics.median(ratios),
        "speedup_min": min(ratios),
        "speedup_max": max(ratios),
        "rows": rows,
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"2 workers vs 1: median speed-up {result['speedup_median']:.2f}x "
            f"(min {result['speedup_min']:.2f}, max {result['speedup_max']:.2f}; "
            f"{args.repeat} paired repeats of {args.trials} identical trials)"
        )


if __name__ == "__main__":
    main()
