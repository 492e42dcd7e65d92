"""Wall time of a whole `dancempc compare EXPERIMENT` process (every mode, default figures).

Runs the real command in a fresh subprocess ``--repeat`` times after one untimed warm-up run and
prints the median wall time, its spread and the median CPU time (user + system of the command
and its worker processes, which a loaded machine inflates much less than the wall time).

It measures what a user with an ordinary Python gets: bytecode cached. The commands run without
``PYTHONDONTWRITEBYTECODE`` (set in some shells, which would make every process recompile
dancempc's sources, seconds of ``compile``), and the warm-up run writes the cache.
Target (issue 13): ccl_push <= 1.5 s, long_routine <= 3 s, on a quiet 2-core machine.

    .venv/bin/python benchmarks/compare_ccl.py [--repeat 5] [--experiment experiments/ccl_push.yaml]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run(experiment: str, out: Path, env: dict[str, str]) -> tuple[float, float]:
    """One whole command: (wall [s], CPU [s]) of the process and the children it waited for."""
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "dancempc.cli", "compare", experiment, "--out", str(out), "-q"],
        check=True, capture_output=True, env=env, cwd=REPO,
    )  # fmt: skip
    return time.perf_counter() - t0, _children_cpu_s() - cpu0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--experiment", default=str(REPO / "experiments" / "ccl_push.yaml"))
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--json-out", default=None, help="also write the result to this file")
    args = parser.parse_args()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    walls, cpus = [], []
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        _run(args.experiment, Path(tmp) / "warm-up", env)
        for i in range(args.repeat):
            wall, cpu = _run(args.experiment, Path(tmp) / f"cmp{i}", env)
            walls.append(wall)
            cpus.append(cpu)
    result = {
        "median_s": statistics.median(walls),
        "min_s": min(walls),
        "max_s": max(walls),
        "cpu_median_s": statistics.median(cpus),
        "runs": len(walls),
        "load_1min": [load_before, os.getloadavg()[0]],
        "bytecode": "cached (without PYTHONDONTWRITEBYTECODE, after one warm-up run)",
    }
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"dancempc compare {Path(args.experiment).name}: median {result['median_s']:.2f} s "
            f"(min {result['min_s']:.2f}, max {result['max_s']:.2f}, {len(walls)} runs; "
            f"CPU {result['cpu_median_s']:.2f} s; bytecode {result['bytecode']}; load "
            f"{load_before:.1f} -> {result['load_1min'][1]:.1f})"
        )


if __name__ == "__main__":
    main()
