"""Issue 11: one registry of metrics used everywhere; honest lags (beat and partner).

The registry (``dancempc.metrics.METRICS``) names every key of ``metrics.compute``; the
comparison table, tuning objectives and constraints and the README's table read it, so none can
drift. The lags are checked on hand-made signals with a known answer.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dancempc import metrics
from dancempc.cli import format_table
from dancempc.config import ReferenceConfig, StepSpec
from dancempc.reference import build_reference
from tests.conftest import cached_run

# ------------------------------------------------------------------------------ registry


def test_readme_metric_table_is_current(repo):
    """The README's metric table is generated from the registry (``python -m dancempc.metrics
    --readme README.md``) and kept in sync by this test."""
    text = (repo / "README.md").read_text()
    block = text.split(metrics.README_START, 1)[1].split(metrics.README_END, 1)[0]
    assert block.strip() == metrics.metrics_reference().strip()
    for m in metrics.METRICS:
        assert f"| `{m.name}` | {m.unit} |" in block


def test_update_readme_rewrites_only_the_block(tmp_path):
    path = tmp_path / "README.md"
    path.write_text(f"head\n{metrics.README_START}\nold\n{metrics.README_END}\ntail\n")
    assert metrics.update_readme(path) is True
    text = path.read_text()
    assert text.startswith("head\n") and text.endswith("tail\n") and "old" not in text
    assert metrics.update_readme(path) is False
    assert not list(tmp_path.glob("*.tmp"))


def test_comparison_table_rows_are_the_registry_summary():
    """``format_table`` shows the outcome, then exactly the registry's summary metrics, in order,
    with units."""
    values = {n: 1.0 for n in metrics.METRIC_NAMES} | {"partner_lag_s": None}
    lines = format_table({"paper": values, "mpc": values}).splitlines()[2:]
    assert [line.split()[0] for line in lines] == ["outcome", *metrics.SUMMARY_NAMES]
    units = {line.split()[0]: line.split()[1] for line in lines}
    assert units["force_rms_n"] == "N" and units["partner_lag_s"] == "s"
    assert lines[1 + list(metrics.SUMMARY_NAMES).index("partner_lag_s")].split()[-1] == "-"
    assert set(metrics.SUMMARY_NAMES) <= set(metrics.METRIC_NAMES)


def test_every_registry_metric_is_a_valid_tuning_objective_and_constraint():
    """The old hand list missed five metrics (``safety_interventions`` was "unknown")."""
    from dancempc import tune

    assert set(tune.METRIC_NAMES) == set(metrics.METRIC_NAMES)
    for name in metrics.METRIC_NAMES:
        assert tune.ObjectiveSpec(minimize={name: 1.0}).metrics == [name]
        assert str(tune.Constraint(metric=name, op="<=", bound=1.0)) == f"{name} <= 1"
    with pytest.raises(ValueError, match="unknown metric"):
        tune.Constraint(metric="no_such_metric", op="<=", bound=1.0)


def test_timing_metrics_are_the_wall_clock_ones():
    timing = {m.name for m in metrics.METRICS if m.timing}
    assert timing == {"solve_time_median_s", "solve_time_p99_s", "solve_time_max_s", "wall_time_s"}


# ------------------------------------------------------------------------------ beat lag


def _reference(*steps: tuple[str, float]):
    return build_reference(
        ReferenceConfig(routine=[StepSpec(step=s, duration_s=d) for s, d in steps])
    )


def test_step_speed_is_the_path_length_not_the_chord():
    """CCL: 1.000 m straight, ~1.09 m along the spline (issue 11); the speed uses the path."""
    ref = _reference(("CCL", 6.0))
    chord = float(np.hypot(*(ref.pose(6.0)[:2] - ref.pose(0.0)[:2])))
    assert chord == pytest.approx(1.0, abs=1e-9)
    speed = metrics.step_speeds(ref)[0]
    assert speed * 6.0 == pytest.approx(1.092, abs=0.01)
    # An independent length: integrate the spline's speed (scipy quad), to 1e-4 m.
    from scipy.integrate import quad

    length, _ = quad(lambda t: float(np.hypot(*ref.velocity(t)[:2])), 0.0, 6.0, limit=200)
    assert speed * 6.0 == pytest.approx(length, abs=1e-4)


def test_rest_step_lag_uses_the_dance_speed_not_a_floor():
    """A REST step's lag is its gap over the routine's mean moving speed (was gap / 1e-3 m/s)."""
    ref = _reference(("CCL", 6.0), ("REST", 2.0))
    speeds = metrics.step_speeds(ref)
    assert speeds[1] == pytest.approx(speeds[0])  # the only moving step sets the dance speed
    t = np.arange(0.0, 8.0 + 1e-9, 0.02)
    xd, yd = ref.pose(t)[:, 0], ref.pose(t)[:, 1]
    x = xd - 0.05 * (t > 6.5)  # 5 cm behind during the rest
    lags = metrics.beat_lags(t, x, yd, xd, yd, ref.step_end_times_s, speeds)
    assert lags[0] == pytest.approx(0.0, abs=1e-12)
    assert lags[1] == pytest.approx(0.05 / speeds[0], rel=1e-9)
    assert lags[1] < 1.0  # the old floor made this 50 s


def test_routine_that_never_moves_has_no_beat_lag():
    ref = _reference(("REST", 3.0))
    assert np.all(metrics.step_speeds(ref) == 0.0)
    t = np.arange(0.0, 3.0 + 1e-9, 0.02)
    lags = metrics.beat_lags(t, t * 0 + 0.1, 0 * t, 0 * t, 0 * t, ref.step_end_times_s, [0.0])
    assert lags.size == 0


def test_track_final_is_at_the_end_of_the_routine():
    t = np.arange(0.0, 3.0, 0.5)
    x = np.array([0.0, 0.0, 0.3, 0.0, 0.9, 0.9])
    zeros = np.zeros_like(t)
    assert metrics.track_final(x, zeros, zeros, zeros, t, 1.0) == pytest.approx(0.3)
    assert metrics.track_final(x, zeros, zeros, zeros, t, 10.0) == pytest.approx(0.9)
    assert metrics.track_final(x, zeros, zeros, zeros) == pytest.approx(0.9)


# --------------------------------------------------------------------------- partner lag


def _signals(lag_s: float, dt: float = 0.02, scale: float = 1.0, angle: float = 0.0):
    t = np.arange(0.0, 10.0, dt)

    def v(tt):
        return np.column_stack([np.sin(0.9 * tt) * np.exp(-0.1 * tt), np.cos(0.5 * tt) ** 3])

    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return (v(t - lag_s) * scale) @ rot.T, v(t) @ rot.T


@pytest.mark.parametrize("lag_s", [0.0, 0.13, 0.3, -0.07, 0.224])
def test_partner_lag_recovers_a_known_shift(lag_s):
    """A robot velocity that is the partner's delayed by ``lag_s``: found to 2 ms (sub-tick)."""
    robot, partner = _signals(lag_s)
    assert metrics.partner_lag(robot, partner, 0.02) == pytest.approx(lag_s, abs=2e-3)


def test_partner_lag_ignores_scale_and_rotation():
    """A partner on a 25 % larger path, the world turned: the same lag (to 1e-9 s)."""
    base = metrics.partner_lag(*_signals(0.2), 0.02)
    assert metrics.partner_lag(*_signals(0.2, scale=0.8, angle=1.1), 0.02) == pytest.approx(
        base, abs=1e-9
    )


def test_partner_lag_is_nan_without_motion():
    zeros = np.zeros((100, 2))
    assert math.isnan(metrics.partner_lag(zeros, _signals(0.1)[1][:100], 0.02))


def test_partner_lag_of_runs():
    """Defined (a number) with a leading partner, ``None`` for a scripted human."""
    assert (
        metrics.compute(cached_run("ccl_push", (("plant.kind", "linear"),)))["partner_lag_s"]
        is None
    )
    run = cached_run(
        "leading_partner",
        (("plant.kind", "linear"), ("corrector.mode", "mpc"), ("duration_s", 4.0)),
    )
    lag = metrics.compute(run)["partner_lag_s"]
    assert isinstance(lag, float) and 0.0 < lag < metrics.PARTNER_MAX_LAG_S
