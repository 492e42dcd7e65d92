"""Control-rate invariance: a limit stated in seconds acts at the same time at every rate.

The safety supervisor's watchdog and solver-fault limits and the MPC's fallback limit count
ticks; they are configured in seconds (``safety.watchdog_s``, ``safety.solver_fault_s``,
``corrector.mpc.max_fallback_s``) and converted to whole ticks. Before, they were given in ticks:
the same experiment braked 60 ms after a solver failure at 50 Hz, 15 ms at 200 Hz and 3 ms at
1 kHz (found by running ``faults/solver_max_iter`` at four rates). The property: one experiment
at 50-1000 Hz brakes at the same music time, to float rounding (the limits are whole ticks at
every rate used here).

``corrector.mpc.horizon`` stays a number of steps (the QP's size, docs/mpc.md): its length in
seconds scales with the period, so the MPC cases scale it to keep 0.2 s.
"""

from __future__ import annotations

from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc import simulate
from dancempc.config import CorrectorFaultConfig
from dancempc.errors import ConfigError
from dancempc.faults import window_ticks
from tests.conftest import EXPERIMENTS

TIME_ATOL_S = 1e-9


def _at_rate(rate_hz: float, mode: str, **updates: Any) -> Any:
    config = cfg.load(EXPERIMENTS / "faults" / "solver_max_iter.yaml")
    imu = max(rate_hz, 200.0)
    return config.with_updates(
        {
            "control.rate_hz": rate_hz,
            "imu.rate_hz": imu,
            "plant.rate_hz": max(1000.0, imu),
            "corrector.mode": mode,
            "duration_s": 1.9,
            **updates,
        }
    )


def _first(run: Any, reason: str) -> float:
    return min(e.t_s for e in run.extras["safety_events"] if e.reason == reason)


@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 200.0, 1000.0])
def test_solver_fault_brake_at_the_same_time_at_every_rate(rate_hz):
    """Failures from 1.5 s: the brake at 1.56 s (solver_fault_s = 0.06 s) at 50-1000 Hz; with
    solver_fault_s relaxed, the watchdog's at 1.60 s (watchdog_s = 0.1 s)."""
    run = simulate.run(_at_rate(rate_hz, "paper"))
    assert _first(run, "solver_fault") == pytest.approx(1.56, abs=TIME_ATOL_S)
    run = simulate.run(_at_rate(rate_hz, "paper", **{"safety.solver_fault_s": 1.0}))
    assert _first(run, "watchdog") == pytest.approx(1.60, abs=TIME_ATOL_S)


@pytest.mark.parametrize("rate_hz", [50.0, 200.0])
def test_mpc_fallback_lasts_the_same_time_at_every_rate(rate_hz):
    """The MPC drives its shifted plan for max_fallback_s = 0.06 s, then brakes, at 50 and
    200 Hz (horizon 0.2 s at both); the supervisor's solver-fault brake at 1.56 s."""
    dt = 1.0 / rate_hz
    run = simulate.run(_at_rate(rate_hz, "mpc", **{"corrector.mpc.horizon": round(0.2 / dt)}))
    t, fallback = run["t_s"], run["fallback"]
    shifted = t[fallback == "shifted_plan"]
    braking = t[fallback == "brake"]
    assert shifted.min() == pytest.approx(1.5, abs=TIME_ATOL_S)
    assert shifted.max() == pytest.approx(1.56 - dt, abs=TIME_ATOL_S)
    assert braking.min() == pytest.approx(1.56, abs=TIME_ATOL_S)
    assert _first(run, "solver_fault") == pytest.approx(1.56, abs=TIME_ATOL_S)


@pytest.mark.parametrize(
    ("key", "new"),
    [
        ("safety.watchdog_ticks", "watchdog_s"),
        ("safety.solver_fault_ticks", "solver_fault_s"),
        ("corrector.mpc.max_fallback_ticks", "max_fallback_s"),
    ],
)
def test_a_limit_in_ticks_is_a_clear_error_naming_its_new_key(key, new):
    """An old key (in ticks) names the key in seconds and how to convert (exit 2 in the CLI)."""
    section, _, leaf = key.rpartition(".")
    raw: dict[str, Any] = {"name": "x", "reference": {"routine": [{"step": "CCL"}]}}
    node = raw
    for part in section.split("."):
        node = node.setdefault(part, {})
    node[leaf] = 3
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(raw)
    text = str(info.value)
    assert key in text and new in text and "control.rate_hz" in text


@settings(max_examples=300, deadline=None)
@given(
    start_ticks=st.integers(0, 5000),
    start_fraction=st.floats(0.0, 1.0, exclude_max=True),
    duration_ticks=st.floats(0.01, 500.0),
    rate_hz=st.sampled_from([30.0, 50.0, 200.0, 1000.0]),
)
def test_a_fault_window_fails_the_ticks_inside_it(
    start_ticks, start_fraction, duration_ticks, rate_hz
):
    """``safety.inject``: the failed ticks are those with ``start <= k dt < start + duration``
    (the first one at or after the start if the window holds none), whatever the rate. Rounding
    to the nearest tick failed the tick at 1.00 s for a window from 1.01 s at 50 Hz."""
    dt = 1.0 / rate_hz
    start = (start_ticks + start_fraction) * dt
    fault = CorrectorFaultConfig(status="max_iter", start_s=start, duration_s=duration_ticks * dt)
    ticks = window_ticks(fault, dt)
    slack = 1e-9 * (start + fault.duration_s)
    assert ticks[0] * dt >= start - slack
    assert (ticks[0] - 1) * dt < start + slack
    if len(ticks) > 1:
        assert ticks[-1] * dt < start + fault.duration_s + slack
    assert ticks[-1] * dt + dt >= start + fault.duration_s - slack


def test_a_fault_window_at_half_a_tick():
    fault = CorrectorFaultConfig(status="max_iter", start_s=1.01, duration_s=0.04)
    assert list(window_ticks(fault, 0.02)) == [51, 52]


@pytest.mark.parametrize(
    ("item", "named"),
    [
        ("safety.watchdog_ticks=5", "safety.watchdog_s"),
        ("safety.solver_fault_ticks=3", "safety.solver_fault_s"),
        ("corrector.mpc.max_fallback_ticks=3", "corrector.mpc.max_fallback_s"),
    ],
)
def test_set_of_a_limit_in_ticks_exits_2_naming_its_new_key(tmp_path, capsys, item, named):
    """``--set safety.watchdog_ticks=5`` said "no such key"; it names the key in seconds."""
    from dancempc.cli import main

    out = tmp_path / "out"
    exp = str(EXPERIMENTS / "ccl_push.yaml")
    assert main(["run", exp, "--out", str(out), "-q", "--set", item]) == 2
    err = capsys.readouterr().err
    assert named in err and "control.rate_hz" in err
    assert not out.exists()
