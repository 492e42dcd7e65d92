"""MPC terminal cost: the Riccati cost-to-go (``terminal_cost: dare``) against the weight.

Runs experiments (default: ``ccr_pull`` and ``long_routine``, which no MPC parameter was tuned on)
in MPC mode with horizon N = 10 and N = 25 and both terminal costs, and prints one markdown
table: music tracking (RMS and final), the handle force, and the median and 99th-percentile
solve time (wall clock: on a loaded machine, say so).

    .venv/bin/python benchmarks/terminal_cost.py [--experiments A.yaml B.yaml] [--horizons 10 25]
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT = ("experiments/ccr_pull.yaml", "experiments/long_routine.yaml")
COLUMNS = (
    ("track_rms_m", "music rms [m]", "{:.4f}"),
    ("track_final_m", "final [m]", "{:.4f}"),
    ("force_rms_n", "F rms [N]", "{:.2f}"),
    ("solve_time_median_s", "solve median [ms]", "{:.2f}"),
    ("solve_time_p99_s", "solve p99 [ms]", "{:.2f}"),
)


def main() -> None:
    from dancempc import config as cfg
    from dancempc import metrics, simulate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--experiments", nargs="+", default=list(DEFAULT))
    parser.add_argument("--horizons", nargs="+", type=int, default=[10, 25])
    args = parser.parse_args()
    header = "| experiment | N | terminal | " + " | ".join(t for _, t, _ in COLUMNS) + " |"
    rows = [header, "|" + "---|" * (len(COLUMNS) + 3)]
    for path in args.experiments:
        base = cfg.load(REPO / path)
        for n in args.horizons:
            for terminal in ("weight", "dare"):
                run = simulate.run(
                    base.with_updates(
                        {
                            "corrector.mode": "mpc",
                            "corrector.mpc.horizon": n,
                            "corrector.mpc.terminal_cost": terminal,
                            "solver.time_budget_s": 10.0,
                        }
                    )
                )
                m = metrics.compute(run)
                cells = [Path(path).stem, str(n), terminal]
                for key, _, fmt in COLUMNS:
                    value = m[key] * (1e3 if key.startswith("solve_time") else 1.0)
                    cells.append(fmt.format(value))
                rows.append("| " + " | ".join(cells) + " |")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
