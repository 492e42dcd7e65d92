"""The partner scenarios (experiments/partners/) in every mode: one markdown table.

For each scenario and mode: RMS and peak handle force, partner lag (if the metric exists), human
effort, minimum port energy, music tracking and safety stops.

    .venv/bin/python benchmarks/partners.py [--modes paper mpc] [--out FILE.md] [--json-out FILE]
    .venv/bin/python benchmarks/partners.py --dir benchmarks/partners_tune   # tune-only partners

``experiments/partners/`` holds the scenarios the README reports (tune and check-only, see
docs/following.md); ``benchmarks/partners_tune/`` more tune-only partners (no golden run).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dancempc.modes import MODES

REPO = Path(__file__).resolve().parents[1]
COLUMNS = (
    ("force_rms_n", "F rms [N]", "{:.1f}"),
    ("force_peak_n", "F peak [N]", "{:.0f}"),
    ("partner_lag_s", "lag [s]", "{:.2f}"),
    ("effort_j", "effort [J]", "{:.1f}"),
    ("port_energy_min_j", "E port min [J]", "{:.2f}"),
    ("track_rms_m", "music rms [m]", "{:.3f}"),
    ("limit_violation_ticks", "limit ticks", "{:d}"),
    ("safety_stops", "stops", "{:d}"),
)


def main() -> None:
    import yaml

    from dancempc import config as cfg
    from dancempc import metrics, simulate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--modes", nargs="+", default=list(MODES))
    parser.add_argument(
        "--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides (YAML values)"
    )
    parser.add_argument(
        "--dir",
        default=str(REPO / "experiments" / "partners"),
        help="folder of partner scenarios (default experiments/partners)",
    )
    parser.add_argument("--out", default=None, help="write the markdown table here")
    parser.add_argument("--json-out", default=None, help="write every metric as JSON here")
    args = parser.parse_args()
    overrides = {k: yaml.safe_load(v) for k, v in (item.split("=", 1) for item in args.set)}
    rows, everything = [], {}
    for path in sorted(Path(args.dir).glob("*.yaml")):
        base = cfg.load(path).with_updates(overrides) if overrides else cfg.load(path)
        for mode in args.modes:
            values = metrics.compute(simulate.run(base.with_updates({"corrector.mode": mode})))
            everything[f"{path.stem}/{mode}"] = values
            cells = [path.stem, mode]
            for key, _, fmt in COLUMNS:
                v = values.get(key)
                cells.append("-" if v is None else fmt.format(int(v) if "d" in fmt else v))
            rows.append("| " + " | ".join(cells) + " |")
    header = "| partner | mode | " + " | ".join(title for _, title, _ in COLUMNS) + " |"
    table = "\n".join([header, "|" + "---|" * (len(COLUMNS) + 2), *rows])
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(everything, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
