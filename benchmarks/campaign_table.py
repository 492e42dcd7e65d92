"""One markdown table from campaign directories (`dancempc compare EXP --seeds N --out DIR`).

For each campaign and a few headline metrics: the mean [95 % bootstrap CI] of paper and MPC mode,
the paired difference mpc - paper with its CI, and the Wilcoxon p-value (statistics.json).

    .venv/bin/python benchmarks/campaign_table.py DIR [DIR ...] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

KEYS = (
    "force_rms_n",
    "effort_j",
    "track_rms_m",
    "track_final_m",
    "beat_lag_s",
    "jerk_rms_mps3",
    "limit_violation_ticks",
)


def _cell(s: dict[str, float], signed: bool = False) -> str:
    f = "{:+.3g}" if signed else "{:.3g}"
    return f"{f.format(s['mean'])} [{f.format(s['ci95_low'])}, {f.format(s['ci95_high'])}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    lines = [
        "| experiment | metric | paper | mpc | mpc - paper | p |",
        "|---|---|---|---|---|---|",
    ]
    for d in args.dirs:
        stats = json.loads((Path(d) / "statistics.json").read_text())
        info = stats["_campaign"]
        name = f"{info['experiment']} (n = {len(info['paired_seeds'])})"
        modes = info["modes"]
        for key in KEYS:
            e = stats[key]
            lines.append(
                f"| {name} | {key} | {_cell(e[modes[0]])} | {_cell(e[modes[-1]])} | "
                f"{_cell(e['difference'], True)} | {e['p_value']:.2g} |"
            )
            name = ""
    table = "\n".join(lines)
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")


if __name__ == "__main__":
    main()
