"""Metrics of ccl_push, ccr_pull and leading_partner at three start poses, both modes.

The same dance started elsewhere on the floor, facing elsewhere, must give the same numbers
(issue 11): this prints one markdown table, with the largest relative spread of each metric over
the poses, and with ``--write`` puts it into docs/frames.md between its markers.

Solves are timed on a fake clock (:class:`dancempc.clock.StepClock`, 0 s per solve) so that a
loaded machine cannot add late-solve fallbacks to a table about frames; ``--wall-clock`` uses the
real clock.

    .venv/bin/python benchmarks/frames_table.py [--plant pinocchio|linear] [--write]
"""

from __future__ import annotations

import argparse
import json
import math
from contextlib import nullcontext
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "frames.md"
START = "<!-- frames-table:start -->"
END = "<!-- frames-table:end -->"
SCENARIOS = ("ccl_push", "ccr_pull", "leading_partner")
POSES = ((0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2), (3.0, -2.0, 2.5))
"""(dx [m], dy [m], dtheta [rad]) of the rigid motion applied to the experiment's world."""
COLUMNS = (
    ("track_rms_m", "{:.5f}"),
    ("track_final_m", "{:.5f}"),
    ("compliance_m_per_ns", "{:.3e}"),
    ("force_rms_n", "{:.3f}"),
    ("effort_j", "{:.3f}"),
    ("beat_lag_s", "{:.4f}"),
    ("partner_lag_s", "{:.4f}"),
    ("limit_violation_ticks", "{:d}"),
    ("fallbacks", "{:d}"),
)


def _cell(value: object, fmt: str) -> str:
    if value is None:
        return "-"
    return fmt.format(int(value) if "d" in fmt else value)  # type: ignore[arg-type]


def _spread(values: list[object]) -> float:
    numbers = [float(v) for v in values if v is not None]  # type: ignore[arg-type]
    if not numbers:
        return 0.0
    scale = max(abs(v) for v in numbers)
    return (max(numbers) - min(numbers)) / scale if scale > 0.0 else 0.0


def table(plant: str, wall_clock: bool, everything: dict[str, object] | None = None) -> str:
    """The markdown table (and the command that made it); every metric into ``everything``."""
    from dancempc import clock, metrics, simulate
    from dancempc import config as cfg
    from dancempc.symmetry import moved

    keys = [k for k, _ in COLUMNS]
    header = "| scenario | mode | start pose (x, y, θ) | " + " | ".join(keys) + " |"
    rows = [header, "|" + "---|" * (len(keys) + 3)]
    worst = {k: 0.0 for k in keys}
    timing = nullcontext() if wall_clock else clock.using_clock(lambda: clock.StepClock(0.0))
    with timing:
        for name in SCENARIOS:
            base = cfg.load(REPO / "experiments" / f"{name}.yaml")
            for mode in ("paper", "mpc"):
                config = base.with_updates({"corrector.mode": mode, "plant.kind": plant})
                per_pose = []
                for dx, dy, dth in POSES:
                    values = metrics.compute(simulate.run(moved(config, dx, dy, dth)))
                    per_pose.append(values)
                    pose = f"({dx:g}, {dy:g}, {math.degrees(dth):.0f}°)"
                    if everything is not None:
                        everything[f"{name}/{mode}/{pose}"] = values
                    cells = [_cell(values[k], fmt) for k, fmt in COLUMNS]
                    rows.append(f"| {name} | {mode} | {pose} | " + " | ".join(cells) + " |")
                for k in keys:
                    worst[k] = max(worst[k], _spread([v[k] for v in per_pose]))
    spread = (
        "| **largest relative spread over the poses** | | | "
        + " | ".join(f"{worst[k]:.1e}" for k in keys)
        + " |"
    )
    command = "benchmarks/frames_table.py" + ("" if plant == "pinocchio" else f" --plant {plant}")
    note = (
        f"`.venv/bin/python {command} --write` ({plant} plant, "
        + ("wall clock" if wall_clock else "solves timed on a fake clock")
        + "):"
    )
    return "\n".join([note, "", *rows, spread])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=["pinocchio", "linear"], default="pinocchio")
    parser.add_argument("--wall-clock", action="store_true", help="time solves on the real clock")
    parser.add_argument("--write", action="store_true", help=f"put the table into {DOC.name}")
    parser.add_argument("--json-out", default=None, help="write every metric as JSON here")
    args = parser.parse_args()
    everything: dict[str, object] = {}
    text = table(args.plant, args.wall_clock, everything)
    print(text)
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(everything, indent=2, default=float) + "\n")
    if args.write:
        doc = DOC.read_text()
        head, rest = doc.split(START, 1)
        _, tail = rest.split(END, 1)
        new = f"{head}{START}\n{text}\n{END}{tail}"
        tmp = DOC.with_suffix(".md.tmp")
        tmp.write_text(new)
        tmp.replace(DOC)


if __name__ == "__main__":
    main()
