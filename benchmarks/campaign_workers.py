"""Wall time of a seed campaign (`dancempc compare EXP --seeds N`) with 1 and with K local workers.

Runs the real command in a subprocess for each worker count, ``--repeat`` times, and prints the
median wall time per worker count and the ratio to one worker. Target (issue 18): 50 seeds of
ccl_push with 2 workers in <= 0.6x the time of 1 worker on a 2-core machine. The machine's load
(1-minute load average) is printed with the numbers: a loaded machine cannot show the speed-up.

    .venv/bin/python benchmarks/campaign_workers.py [--seeds 50] [--workers 1 2] [--repeat 1]
        [--experiment experiments/ccl_push.yaml] [--json-out FILE]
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


def _time_campaign(experiment: str, seeds: int, workers: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "dancempc.cli", "compare", experiment, "--seeds", str(seeds),
             "--workers", str(workers), "--out", str(Path(tmp) / "camp")],
            check=True, capture_output=True,
        )  # fmt: skip
        return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiment", default=str(REPO / "experiments" / "ccl_push.yaml"))
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--json-out", default=None, help="also write the results as JSON here")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    medians: dict[int, float] = {}
    for workers in args.workers:
        times = [_time_campaign(args.experiment, args.seeds, workers) for _ in range(args.repeat)]
        medians[workers] = statistics.median(times)
    base = medians[min(medians)]
    result = {
        "experiment": Path(args.experiment).name,
        "seeds": args.seeds,
        "median_s": {str(k): v for k, v in medians.items()},
        "ratio_to_fewest_workers": {str(k): v / base for k, v in medians.items()},
        "load_1min_before": load_before,
        "load_1min_after": os.getloadavg()[0],
        "cpus": os.cpu_count(),
    }
    for workers, t in medians.items():
        print(
            f"{result['experiment']} x {args.seeds} seeds, {workers} worker(s): {t:.1f} s "
            f"(x{t / base:.2f})"
        )
    print(f"load average {load_before:.2f} before, {result['load_1min_after']:.2f} after")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
