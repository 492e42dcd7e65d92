"""Record (or compare) the golden closed-loop runs: every experiment, every mode.

The golden data pin the behaviour of ``simulate.run``: for every experiment in ``experiments/``
(tuning specs and estimator presets excluded), in every corrector mode (``dancempc.modes.MODES``),
the whole ``timeseries.csv`` content (every column but the wall-clock ``solve_time_s``), the
corrected waypoints, the safety events and ``metrics.json`` (every metric but the wall-clock
ones). ``tests/test_golden.py`` runs them afresh and compares.

Usage (from a checkout; ``--repo`` runs another checkout's code with this script)::

    .venv/bin/python tests/golden/record.py tests/golden/data            # re-record
    .venv/bin/python tests/golden/record.py --repo ../other /tmp/g-other  # another checkout
    .venv/bin/python tests/golden/record.py --compare A B                 # bit-for-bit diff

Re-recording changes what "unchanged behaviour" means for everyone: do it only when a change of
behaviour is intended, and say in the commit message which change and why (never to make an
unintended difference go away).

Wall clock: the MPC judges a solve slower than ``solver.time_budget_s`` as late and falls back,
which would make a run depend on the machine's load. The golden runs set the budget to
:data:`TIME_BUDGET_S` (no real solve is that slow; injected late solves, ``safety.inject``, are
late by construction at any budget), so they are deterministic.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

GOLDEN_DIR = Path(__file__).resolve().parent / "data"
"""Where the committed golden runs live."""
TIME_BUDGET_S = 1000.0
"""``solver.time_budget_s`` of the golden runs (see the module docstring) [s]."""
WALL_CLOCK_COLUMNS = frozenset({"solve_time_s"})
"""Timeseries columns measured with the wall clock (not recorded)."""
WALL_CLOCK_METRICS = frozenset(
    {"solve_time_median_s", "solve_time_p99_s", "solve_time_max_s", "wall_time_s"}
)
"""Metrics measured with the wall clock (not recorded)."""
EXTRA_ARRAYS = ("waypoints_corrected",)
FORMAT_VERSION = 1


def experiment_files(repo: Path) -> list[Path]:
    """Every experiment YAML of a checkout.

    Excluded: tuning specs (they list ``experiments:`` or ``search:``) and presets such as
    ``experiments/estimators/*.yaml`` (a config fragment without a ``name``).
    """
    import yaml

    found = []
    for path in sorted((repo / "experiments").rglob("*.yaml")):
        data = yaml.safe_load(path.read_text())
        preset = "name" not in data if isinstance(data, dict) else True  # estimators/*.yaml
        if (
            isinstance(data, dict)
            and not preset
            and "experiments" not in data
            and "search" not in data
        ):
            found.append(path)
    return found


def run_id(repo: Path, path: Path, mode: str) -> str:
    """``ccl_push-mpc``, ``faults.late_solve-paper``: unique over the folder tree."""
    rel = path.relative_to(repo / "experiments").with_suffix("")
    return ".".join(rel.parts) + f"-{mode}"


def golden_config(path: Path, mode: str) -> Any:
    """The experiment as the golden run runs it (mode set, wall-clock lateness disabled)."""
    from dancempc import config as cfg

    return cfg.load(path).with_updates(
        {"corrector.mode": mode, "solver.time_budget_s": TIME_BUDGET_S}
    )


def run_one(path: Path, mode: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run one experiment; return its arrays (npz content) and its JSON summary."""
    import numpy as np

    from dancempc import metrics, simulate

    result = simulate.run(golden_config(path, mode))
    arrays: dict[str, Any] = {}
    for name, values in result.data.items():
        if name in WALL_CLOCK_COLUMNS:
            continue
        values = np.asarray(values)
        arrays[name] = values.astype(str) if values.dtype == object else values.astype(float)
    arrays["waypoints_corrected"] = np.asarray(result.waypoints_corrected, dtype=float)
    values = metrics.compute(result)
    summary = {
        "columns": [n for n in result.data if n not in WALL_CLOCK_COLUMNS],
        "metrics": {k: _json_value(v) for k, v in values.items() if k not in WALL_CLOCK_METRICS},
        "safety_events": [
            [float(e.t_s), str(e.reason), str(e.detail)]
            for e in result.extras.get("safety_events", [])
        ],
        "plant_time_at_start_s": _json_value(result.extras.get("plant_time_at_start_s")),
        "n_ticks": int(result.extras.get("n_ticks", len(arrays["t_s"]))),
    }
    return arrays, summary


def _json_value(value: Any) -> Any:
    """JSON-safe and exact: floats as ``{"hex": float.hex()}`` (NaN and inf included)."""
    import numpy as np

    if value is None or isinstance(value, (bool, str, np.bool_)):
        return value if not isinstance(value, np.bool_) else bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return {"hex": float(value).hex()}
    if isinstance(value, dict):
        return {str(k): _json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_json_value(v) for v in value]
    return str(value)


def record(out: Path, repo: Path, only: list[str] | None = None) -> dict[str, Any]:
    """Run every experiment in every mode and write ``<id>.npz`` and ``summary.json`` to ``out``.

    Raises
    ------
    FileExistsError
        If ``out`` holds a recording and ``only`` is not given (nothing is overwritten by
        accident: remove it first when re-recording).
    """
    import numpy as np

    from dancempc.modes import MODES

    out.mkdir(parents=True, exist_ok=True)
    summary_path = out / "summary.json"
    if summary_path.exists() and not only:
        raise FileExistsError(f"{summary_path} exists: remove {out} first to re-record it all")
    summary: dict[str, Any] = (
        json.loads(summary_path.read_text()) if summary_path.exists() else {"runs": {}}
    )
    for path in experiment_files(repo):
        for mode in MODES:
            rid = run_id(repo, path, mode)
            if only and not any(o in rid for o in only):
                continue
            arrays, info = run_one(path, mode)
            tmp = out / f".{rid}.tmp.npz"
            np.savez_compressed(tmp, **arrays)
            tmp.replace(out / f"{rid}.npz")
            summary["runs"][rid] = info
            print(f"{rid}: {info['n_ticks']} ticks", flush=True)  # progress (no wall clock)
    summary["format_version"] = FORMAT_VERSION
    summary["time_budget_s"] = TIME_BUDGET_S
    summary["recorded_from"] = _git_describe(repo)
    summary["runs"] = dict(sorted(summary["runs"].items()))
    tmp = out / ".summary.tmp.json"
    tmp.write_text(json.dumps(summary, indent=1) + "\n")
    tmp.replace(summary_path)
    return summary


def _git_describe(repo: Path) -> str:
    try:
        commit = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--", "dancempc"],
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return "unknown"
    return commit + (" (dancempc/ modified)" if dirty else "")


# ------------------------------------------------------------------------------- comparing


def load_run(directory: Path, rid: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The arrays and the summary entry of one recorded run."""
    import numpy as np

    summary = json.loads((directory / "summary.json").read_text())
    with np.load(directory / f"{rid}.npz") as data:
        arrays = {k: data[k] for k in data.files}
    return arrays, summary["runs"][rid]


def differences(
    expected: tuple[dict[str, Any], dict[str, Any]],
    actual: tuple[dict[str, Any], dict[str, Any]],
    rtol: float = 0.0,
) -> list[str]:
    """What differs between two runs, one line each (empty: equal).

    Floats compare as ``|a - b| <= rtol * max(1, max |a| of the column)`` with NaN equal to NaN
    (``rtol = 0``: bit for bit, except that any NaN equals any NaN); strings, the column set, the
    safety events and the metrics exactly (metrics with ``rtol`` too).
    """
    import numpy as np

    (ea, es), (aa, as_) = expected, actual
    lines: list[str] = []
    if es["columns"] != as_["columns"]:
        lines.append(f"columns differ: {es['columns']} vs {as_['columns']}")
    for name in sorted(set(ea) | set(aa)):
        if name not in ea or name not in aa:
            lines.append(f"{name}: only in {'expected' if name in ea else 'actual'}")
            continue
        a, b = ea[name], aa[name]
        if a.shape != b.shape:
            lines.append(f"{name}: shape {a.shape} vs {b.shape}")
            continue
        if a.dtype.kind in "US" or b.dtype.kind in "US":
            bad = np.flatnonzero(a.astype(str) != b.astype(str))
            if bad.size:
                k = int(bad[0])
                lines.append(f"{name}: {bad.size} rows differ, first row {k}: {a[k]!r} vs {b[k]!r}")
            continue
        same_nan = np.isnan(a) & np.isnan(b)
        diff = np.where(same_nan, 0.0, np.abs(a - b))
        scale = max(1.0, float(np.nanmax(np.abs(a), initial=0.0)))
        bad = np.flatnonzero(~(diff <= rtol * scale))
        if bad.size:
            k = int(bad[0])
            lines.append(
                f"{name}: {bad.size} entries differ (max |diff| {float(np.nanmax(diff)):.3g}, "
                f"allowed {rtol * scale:.3g}), first at {np.unravel_index(k, a.shape)}: "
                f"{a.flat[k]!r} vs {b.flat[k]!r}"
            )
    for key in ("safety_events", "n_ticks", "plant_time_at_start_s"):
        if es.get(key) != as_.get(key):
            lines.append(f"{key}: {es.get(key)!r} vs {as_.get(key)!r}")
    em, am = es["metrics"], as_["metrics"]
    for key in sorted(set(em) | set(am)):
        x, y = _number(em.get(key)), _number(am.get(key))
        if isinstance(x, float) and isinstance(y, float):
            if (math.isnan(x) and math.isnan(y)) or abs(x - y) <= rtol * max(1.0, abs(x)):
                continue
        elif x == y:
            continue
        lines.append(f"metric {key}: {x!r} vs {y!r}")
    return lines


def _number(value: Any) -> Any:
    if isinstance(value, dict) and "hex" in value:
        return float.fromhex(value["hex"])
    return value


def compare_dirs(expected: Path, actual: Path, rtol: float = 0.0) -> dict[str, list[str]]:
    """Differences per run id between two recordings (missing runs included)."""
    e = json.loads((expected / "summary.json").read_text())["runs"]
    a = json.loads((actual / "summary.json").read_text())["runs"]
    out: dict[str, list[str]] = {}
    for rid in sorted(set(e) | set(a)):
        if rid not in e or rid not in a:
            out[rid] = [f"only in {'expected' if rid in e else 'actual'}"]
            continue
        lines = differences(load_run(expected, rid), load_run(actual, rid), rtol)
        if lines:
            out[rid] = lines
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", help="directory to record into (or, with --compare, the first)")
    parser.add_argument("second", nargs="?", help="with --compare: the second directory")
    parser.add_argument("--repo", default=None, help="checkout whose code runs (default: this)")
    parser.add_argument("--only", nargs="*", help="record only run ids containing these")
    parser.add_argument("--compare", action="store_true", help="compare two recordings")
    parser.add_argument("--rtol", type=float, default=0.0, help="with --compare (0: exact)")
    args = parser.parse_args(argv)
    if args.compare:
        if not args.second:
            parser.error("--compare needs two directories")
        diffs = compare_dirs(Path(args.out), Path(args.second), args.rtol)
        for rid, lines in diffs.items():
            print(f"{rid}:")
            for line in lines:
                print(f"  {line}")
        print("identical" if not diffs else f"{len(diffs)} runs differ")
        return 1 if diffs else 0
    repo = Path(args.repo).resolve() if args.repo else Path(__file__).resolve().parents[2]
    sys.path.insert(0, str(repo))
    import dancempc

    if Path(dancempc.__file__).resolve().parents[1] != repo:
        print(f"error: imported dancempc from {dancempc.__file__}, not {repo}", file=sys.stderr)
        return 2
    record(Path(args.out), repo, args.only)
    return 0


if __name__ == "__main__":
    sys.exit(main())
