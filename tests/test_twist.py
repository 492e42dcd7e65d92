"""The twist channel (issue 11, item 3): a held twist stays, its release is not a reverse twist."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.twist import RestDetector, TwistChannel
from tests.conftest import cached_run, experiment

DT = 0.005


def _hold_window(name: str = "twist_hold") -> tuple[float, float, float]:
    cfg = experiment(name)
    w = cfg.human.windows[0]
    settle = cfg.expect["hold_settle_s"]
    return w.start_s + settle, w.start_s + w.duration_s - w.ramp_s, w.start_s + w.duration_s


def _check_hold(run, fraction: float) -> tuple[float, float, float]:
    """(min relative twist during the hold / its peak, most negative accepted torque after)."""
    t = run["t_s"]
    hold0, hold1, release = _hold_window()
    hold = (t >= hold0) & (t <= hold1)
    twist = run["twist_rel_rad"]
    peak = float(np.max(twist[(t >= hold0 - 1.0) & (t <= hold1)]))
    ratio = float(np.min(twist[hold])) / peak
    reverse = float(np.min(run["accepted_z_nm"][t >= release]))
    return ratio, reverse, peak


@pytest.mark.parametrize("mode", ["paper", "mpc"])
@pytest.mark.parametrize("kind", ["paper", "vqf"])
def test_twist_hold_is_felt_while_held_and_no_reverse_on_release(mode: str, kind: str) -> None:
    """4 N m held for 3 s: relative twist >= 0.5 x its peak throughout the hold; after the
    release no negative (reverse) twist torque is ever accepted; the estimate follows the true
    twist within 0.01 rad during the hold."""
    run = cached_run("twist_hold", (("corrector.mode", mode), ("estimator.kind", kind)))
    fraction = experiment("twist_hold").expect["hold_fraction_min"]
    ratio, reverse, peak = _check_hold(run, fraction)
    assert peak > 0.03  # the twist is really felt (4 N m on the torsion spring: ~0.05 rad)
    assert ratio >= fraction
    assert reverse >= 0.0
    t = run["t_s"]
    hold0, hold1, _ = _hold_window()
    hold = (t >= hold0) & (t <= hold1)
    err = run["twist_rad"][hold] - run["twist_true_rad"][hold]
    assert np.max(np.abs(err - err[0])) < 0.01
    assert np.any(run["active_z"][hold] == 1.0)  # a held twist is an intent: it is accepted


def test_the_old_leaky_channel_fails_the_twist_hold() -> None:
    """The test can fail: the 1 s leak fades the held twist and accepts a reverse on release."""
    run = cached_run(
        "twist_hold",
        (("estimator.twist_leak_time_constant_s", 1.0), ("estimator.twist_rezero", False)),
    )
    ratio, reverse, _ = _check_hold(run, 0.5)
    assert ratio < 0.5 and reverse < 0.0


def test_twist_transient_and_push_scenarios_keep_twist_small() -> None:
    """No torque applied (ccl_push): the relative twist stays within 2 dead-bands all the run."""
    run = cached_run("ccl_push")
    m = experiment("ccl_push").estimator.deadband.twist_rad
    assert np.max(np.abs(run["twist_rel_rad"])) <= 2 * m


# ------------------------------------------------------------------------------ the channel


@settings(max_examples=60, deadline=None)
@given(
    data=st.lists(
        st.tuples(st.floats(-0.2, 0.2), st.sampled_from([0.0, DT, 2 * DT]), st.booleans()),
        min_size=1,
        max_size=120,
    ),
    cut=st.integers(0, 120),
    threshold=st.sampled_from([None, 0.003, 0.02]),
    leak=st.sampled_from([None, 0.5]),
)
def test_channel_batch_equals_step(data, cut, threshold, leak) -> None:
    """TwistChannel.batch (vectorised, in two chunks) == step sample by sample (1e-12 rad)."""
    rate, dt, rest = (np.array(x) for x in zip(*data, strict=True))
    rest = np.repeat(rest, 3)  # rests last a few samples
    rate, dt = np.repeat(rate, 3), np.repeat(dt, 3)
    one, two = TwistChannel(threshold, leak), TwistChannel(threshold, leak)
    stepped = [one.step(r, d, s) for r, d, s in zip(rate, dt, rest, strict=True)]
    cut = min(cut, rate.shape[0])
    batched = np.concatenate(
        [two.batch(rate[:cut], dt[:cut], rest[:cut]), two.batch(rate[cut:], dt[cut:], rest[cut:])]
    )
    np.testing.assert_allclose(batched, stepped, atol=1e-12, rtol=0)


def test_held_twist_does_not_fade_and_drift_within_the_deadband_is_rezeroed() -> None:
    """At rest a twist above the threshold is kept exactly; one within it is set to zero."""
    ch = TwistChannel(0.006)
    for _ in range(40):
        ch.step(0.25, DT, False)  # twist to 0.05 rad
    held = ch.twist_rad
    for _ in range(2000):  # 10 s at rest, gyro still
        ch.step(0.0, DT, True)
    assert ch.twist_rad == pytest.approx(held, abs=1e-15) and held == pytest.approx(0.05)
    for _ in range(10):
        ch.step(-1.0, DT, False)  # spring returns: twist back to ~0, then drift
    for _ in range(100):
        ch.step(0.0002, DT, False)
    assert 0.0 < abs(ch.twist_rad) <= 0.006
    ch.step(0.0, DT, True)  # rest onset: within the dead-band -> zero
    assert ch.twist_rad == 0.0


def test_rest_detector_finds_the_bias_at_rest_and_not_while_turning() -> None:
    """Still gyro with bias b: rest after rest_min_t, bias estimate ~b (1e-3 rad/s); a steady
    3 deg/s turn is not rest (its low-pass exceeds the bias clip)."""
    rng = np.random.default_rng(0)
    det = RestDetector(DT, 0.5, 1.5, np.radians(2.0), 0.5, np.radians(2.0))
    b = np.array([0.002, -0.001, 0.003])
    gyro = b + 0.002 * rng.standard_normal((1000, 3))
    acc = np.array([0.0, 0.0, 9.81]) + 0.05 * rng.standard_normal((1000, 3))
    rest, bias = det.batch(gyro, acc, np.full(1000, DT))
    first = int(np.argmax(rest))
    assert 1.5 / DT - 1 <= first <= 1.5 / DT + 5 and rest[first:].all()
    np.testing.assert_allclose(bias[-1], b, atol=1e-3)
    det2 = RestDetector(DT, 0.5, 1.5, np.radians(2.0), 0.5, np.radians(2.0))
    turning = gyro + np.array([0.0, 0.0, np.radians(3.0)])
    rest2, _ = det2.batch(turning, acc, np.full(1000, DT))
    assert not rest2.any()
