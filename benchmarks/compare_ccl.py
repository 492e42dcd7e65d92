"""Wall time of a whole `dancempc compare experiments/ccl_push.yaml` (every mode, all figures).

Runs the real command in a subprocess ``--repeat`` times and prints the median and the spread.
Target (issue 13): ccl_push <= 1.5 s, long_routine <= 3 s, on this 2-core machine.

    .venv/bin/python benchmarks/compare_ccl.py [--repeat 3] [--experiment experiments/ccl_push.yaml]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--experiment", default=str(REPO / "experiments" / "ccl_push.yaml"))
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--json-out", default=None, help="also write the result to this file")
    args = parser.parse_args()
    times = []
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "dancempc.cli", "compare", args.experiment,
                 "--out", str(Path(tmp) / "cmp")],
                check=True, capture_output=True,
            )  # fmt: skip
            times.append(time.perf_counter() - t0)
    result = {
        "median_s": statistics.median(times),
        "min_s": min(times),
        "max_s": max(times),
        "runs": len(times),
    }
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"dancempc compare {Path(args.experiment).name}: median {result['median_s']:.2f} s "
            f"(min {result['min_s']:.2f}, max {result['max_s']:.2f}, {len(times)} runs)"
        )


if __name__ == "__main__":
    main()
