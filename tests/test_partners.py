"""Following a leading partner in closed loop (issue 19): the modes and the partner scenarios."""

from dancempc import metrics
from dancempc.modes import MODES
from tests.conftest import cached_run

# Solves timed by the wall clock could fall back on a loaded machine: a budget it cannot reach.
STEADY = (("solver.time_budget_s", 10.0),)


def _m(name, mode, *items):
    return metrics.compute(cached_run(name, (("corrector.mode", mode), *STEADY, *items)))


def test_modes_are_the_three_of_the_comparison():
    assert MODES == ("paper", "paper_feedback", "mpc")


def test_paper_feedback_keeps_the_offset_and_respects_the_limits():
    """paper_feedback = eq. (15)'s offset on the closed-loop tracker: like paper it keeps the
    push's offset to the end (> 1 cm, MPC rejoins within 5 mm); unlike paper it never asks the
    wheels for more than they have (strong_push)."""
    paper, fb, mpc = (_m("ccl_push", mode) for mode in MODES)
    assert fb["track_final_m"] > 0.01 and paper["track_final_m"] > 0.01
    assert mpc["track_final_m"] < 0.005
    strong = {mode: _m("strong_push", mode) for mode in MODES}
    assert strong["paper"]["demand_violation_ticks"] > 0
    assert strong["paper_feedback"]["demand_violation_ticks"] == 0
    assert strong["mpc"]["demand_violation_ticks"] == 0
