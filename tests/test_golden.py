"""Golden regression: every experiment in every mode behaves as recorded in tests/golden/data.

Each recorded run (``tests/golden/record.py``: the whole timeseries but the wall-clock
``solve_time_s``, the corrected waypoints, the safety events and the metrics but the wall-clock
ones) is run afresh and compared. The tolerance is :data:`RTOL` times the column's magnitude
(at least 1): on the machine that recorded them the runs are bit-identical (``record.py
--compare`` checks that with tolerance 0); the margin only admits last-bit differences of BLAS
kernels that differ between CPUs, far below any change of behaviour.

A failure means that behaviour changed. If that is the point of your change, re-record::

    rm -rf tests/golden/data && .venv/bin/python tests/golden/record.py tests/golden/data
    # or only some runs: .venv/bin/python tests/golden/record.py tests/golden/data --only ccl_push

and say in the commit message which change of behaviour it records and why. Never re-record to
make an unintended difference go away.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest

from dancempc.modes import MODES

REPO = Path(__file__).resolve().parents[1]
RTOL = 1e-12
"""Relative tolerance (see the module docstring)."""


def _record_module() -> ModuleType:
    spec = importlib.util.spec_from_file_location("golden_record", REPO / "tests/golden/record.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


record = _record_module()
SUMMARY = record.GOLDEN_DIR / "summary.json"
RUNS = sorted(json.loads(SUMMARY.read_text())["runs"]) if SUMMARY.exists() else []
PATHS = {
    record.run_id(REPO, path, mode): (path, mode)
    for path in record.experiment_files(REPO)
    for mode in MODES
}


def test_every_experiment_is_recorded() -> None:
    """A new experiment needs a golden recording (and a removed one loses its recording)."""
    assert SUMMARY.exists(), "no golden data: run tests/golden/record.py tests/golden/data"
    assert sorted(PATHS) == RUNS, (
        f"not recorded: {sorted(set(PATHS) - set(RUNS))}; recorded but gone: "
        f"{sorted(set(RUNS) - set(PATHS))} (record with tests/golden/record.py --only ...)"
    )


@pytest.mark.parametrize("rid", RUNS)
def test_run_matches_golden(rid: str) -> None:
    if rid not in PATHS:
        pytest.fail(f"{rid} is recorded but its experiment is gone")
    path, mode = PATHS[rid]
    expected = record.load_run(record.GOLDEN_DIR, rid)
    actual = record.run_one(path, mode)
    # the comparison itself must be able to fail
    assert record.differences(expected, expected, 0.0) == []
    lines = record.differences(expected, actual, RTOL)
    assert not lines, f"{rid} changed behaviour:\n" + "\n".join(lines[:20])


def test_difference_is_detected() -> None:
    """A change of one ulp in one entry, or of one string, is reported."""
    import numpy as np

    rid = RUNS[0]
    arrays, info = record.load_run(record.GOLDEN_DIR, rid)
    changed = dict(arrays)
    x = changed["x_m"].copy()
    x[len(x) // 2] = np.nextafter(x[len(x) // 2], np.inf) + 1e-9
    changed["x_m"] = x
    state = changed["safety_state"].copy()
    state[0] = "stop:watchdog"
    changed["safety_state"] = state
    lines = record.differences((arrays, info), (changed, info), RTOL)
    assert [line.split(":")[0] for line in lines] == ["safety_state", "x_m"]
