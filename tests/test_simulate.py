"""Paper mode end to end on the linear plant (the paper's qualitative results)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import metrics, simulate
from dancempc.config import ticks_covering
from tests.conftest import cached_run, experiment

LINEAR = (("plant.kind", "linear"),)


def _window(run, t0, t1):
    t = run["t_s"]
    return (t >= t0) & (t < t1)


def test_untouched_robot_reads_zero_and_tracks_desired():
    """No person: relative angles exactly zero all run; corrected reference == desired (1 mm)."""
    run = simulate.run(experiment("ccl_push", **dict(LINEAR), **{"human.windows": []}))
    for axis in ("roll", "pitch", "twist"):
        assert np.all(run[f"{axis}_rel_rad"] == 0.0), axis
    for a, u in (("x", "m"), ("y", "m"), ("theta", "rad")):
        np.testing.assert_allclose(run[f"{a}_ref_{u}"], run[f"{a}_des_{u}"], atol=1e-3)


@pytest.mark.parametrize("plant", ["linear", "pinocchio"])
@pytest.mark.parametrize(("name", "sign"), [("ccl_push", +1.0), ("ccr_pull", -1.0)])
def test_paper_behaviour(name, sign, plant):
    """On both plants: pitch responds with the force's sign; roll and twist stay near zero; the
    robot lags the desired path during the push and keeps the offset afterwards."""
    run = cached_run(name, (("plant.kind", plant),))
    assert run.config.plant.kind == plant
    win = run.config.human.windows[0]
    push = _window(run, win.start_s + 0.5, win.start_s + win.duration_s - 0.2)
    pitch = run["pitch_rel_rad"][push]
    assert np.mean(np.sign(pitch) == sign) > 0.95
    assert np.min(np.abs(pitch)) > np.deg2rad(0.3)
    assert np.max(np.abs(run["roll_rel_rad"])) < np.deg2rad(0.3)
    assert np.max(np.abs(run["twist_rel_rad"])) < np.deg2rad(0.3)
    assert np.all(run["active_x"][push] == 1.0)
    # The robot deviates from the desired path during the push ...
    dev = np.hypot(run["x_ref_m"] - run["x_des_m"], run["y_ref_m"] - run["y_des_m"])
    before = _window(run, 0.0, win.start_s)
    assert np.max(dev[before]) < 1e-3
    end_push = win.start_s + win.duration_s + 0.5
    after = _window(run, end_push, 10.0)
    assert dev[after][0] > 0.01
    # ... lags it along the direction of motion ...
    vdes = np.column_stack([np.gradient(run["x_des_m"]), np.gradient(run["y_des_m"])])
    along = (run["x_ref_m"] - run["x_des_m"]) * vdes[:, 0] + (
        run["y_ref_m"] - run["y_des_m"]
    ) * vdes[:, 1]
    assert np.mean(along[push] < 0) > 0.9
    # ... and keeps the offset afterwards (the paper has no recovery): constant to 1 mm.
    assert np.ptp(dev[after]) < 1e-3
    # The actual robot follows the corrected reference.
    err = np.hypot(run["x_m"] - run["x_ref_m"], run["y_m"] - run["y_ref_m"])
    assert np.max(err) < 0.02


def test_same_seed_same_noise():
    """Two runs with the same seed produce identical data; another seed differs."""
    a = simulate.run(experiment("ccl_push", **dict(LINEAR), duration_s=1.0))
    b = simulate.run(experiment("ccl_push", **dict(LINEAR), duration_s=1.0))
    c = simulate.run(experiment("ccl_push", **dict(LINEAR), duration_s=1.0, seed=99))
    np.testing.assert_array_equal(a["pitch_rad"], b["pitch_rad"])
    assert not np.array_equal(a["pitch_rad"], c["pitch_rad"])


def test_metrics_keys():
    """metrics.json holds at least the tracking and force metrics."""
    values = metrics.compute(cached_run("ccl_push", LINEAR))
    for key in ("track_rms_m", "track_final_m", "force_rms_n", "force_peak_n"):
        assert np.isfinite(values[key])
    assert values["force_peak_n"] == pytest.approx(30.0, rel=1e-9)


def test_mpc_torso_model_excites_the_torso_less():
    """With the plant's torso linearisation in the MPC, the untouched robot tilts its own torso
    less (peak true pitch at least 30% lower) while still tracking within 10 cm."""
    peaks = {}
    for torso in (False, True):
        run = simulate.run(
            experiment(
                "ccl_push",
                **{
                    "corrector.mode": "mpc",
                    "human.windows": [],
                    "solver.backend": "daqp",
                    "corrector.mpc.torso_model": torso,
                    "corrector.mpc.w_tilt": 1e4 if torso else 0.0,
                },
            )
        )
        peaks[torso] = np.max(np.abs(run["pitch_true_rad"]))
        dev = np.hypot(run["x_m"] - run["x_des_m"], run["y_m"] - run["y_des_m"])
        assert np.max(dev) < 0.1
    assert peaks[True] < 0.7 * peaks[False]


class _BlasThreadsSeen:
    """A corrector that stands still and records how many threads each BLAS library may use."""

    def __init__(self) -> None:
        self.seen: set[int] = set()

    def reset(self, pose0: np.ndarray) -> None:
        """Nothing to reset."""

    def step(self, inp):
        from threadpoolctl import threadpool_info

        from dancempc.correctors.base import CorrectorOutput

        for pool in threadpool_info():
            if pool["user_api"] == "blas":
                self.seen.add(int(pool["num_threads"]))
        return CorrectorOutput(cmd=np.zeros(3), pose_ref=np.asarray(inp.pose), status="none")


def test_the_closed_loop_runs_blas_on_one_thread_and_restores_it_after():
    """Every tick of simulate.run sees one BLAS thread (so a solve's thread-CPU time is its own
    work and the bits do not depend on the core count: clock.one_blas_thread); afterwards the
    process's own setting is back."""
    from threadpoolctl import threadpool_info, threadpool_limits

    def blas_threads() -> set[int]:
        return {int(p["num_threads"]) for p in threadpool_info() if p["user_api"] == "blas"}

    if not blas_threads():
        pytest.skip("no BLAS library that threadpoolctl can see")
    with threadpool_limits(limits=2, user_api="blas"):
        before = blas_threads()
        corrector = _BlasThreadsSeen()
        simulate.run(experiment("ccl_push", duration_s=0.2), corrector=corrector)
        assert corrector.seen == {1}
        assert blas_threads() == before


@settings(max_examples=200, deadline=None)
@given(
    ticks=st.integers(1, 200_000),
    fraction=st.floats(0.0, 1.0, exclude_max=True),
    rate_hz=st.sampled_from([7.0, 30.0, 50.0, 100.0, 200.0, 1000.0]),
)
def test_a_run_covers_its_duration_and_no_more(ticks, fraction, rate_hz):
    """Ticks ``k dt < T``, for any duration ``T``: the last tick starts before the end and its
    command holds to or past it (the routine runs to its end). A whole number of ticks (within
    the float rounding of ``T / dt``) is exactly that number; ``round`` gave 2 ticks for 2.5
    (half to even) and 4 for 3.5."""
    dt = 1.0 / rate_hz
    duration = (ticks + fraction) * dt
    n = ticks_covering(duration, dt)
    if fraction < 1e-6:
        assert n == ticks
    else:
        assert (n - 1) * dt < duration <= n * dt * (1.0 + 1e-9)
    assert ticks_covering(ticks * dt, dt) == ticks


@pytest.mark.parametrize("ticks", [2.5, 3.5, 4.25])
def test_a_run_of_a_fraction_of_ticks_records_every_tick_before_its_end(ticks):
    """simulate.run: a duration of 2.5 ticks records 3 ticks (0, dt, 2 dt), not 2."""
    config = experiment("ccl_push", **dict(LINEAR), duration_s=ticks * 0.02)
    t = simulate.run(config)["t_s"]
    assert len(t) == math.ceil(ticks)
    np.testing.assert_allclose(t, 0.02 * np.arange(len(t)), atol=1e-12)
