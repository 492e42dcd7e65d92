"""Following a leading partner in closed loop (issue 19): the modes and the partner scenarios."""

from dancempc import metrics
from dancempc.modes import MODES
from tests.conftest import REPO, cached_run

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


def test_default_partner_is_followed_in_mpc_mode():
    """experiments/partners/default.yaml (the leading_partner partner, following on), MPC: the
    force goal (<= 23.6 N RMS, half of the 47.2 N with the defaults), no safety stop, no wheel
    limit violation, a passive port (>= -1 J) and a lag well below the defaults' 0.525 s
    (<= 0.15 s here; 0.12 s measured, README)."""
    from dancempc import config as cfg
    from dancempc import metrics, simulate

    base = cfg.load(REPO / "experiments" / "partners" / "default.yaml")
    m = metrics.compute(
        simulate.run(base.with_updates({"corrector.mode": "mpc", "solver.time_budget_s": 10.0}))
    )
    assert m["force_rms_n"] <= 23.6
    assert m["safety_stops"] == 0 and m["limit_violation_ticks"] == 0
    assert m["port_energy_min_j"] >= -1.0
    assert m["partner_lag_s"] <= 0.15
