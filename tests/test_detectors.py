"""Issue 15: the frozen-IMU and divergence detectors (dancempc/detectors.py)."""

from __future__ import annotations

import numpy as np
import pytest

from dancempc.config import DetectorsConfig
from dancempc.detectors import DivergenceDetector, StuckImuDetector
from dancempc.types import ImuSample

RATE = 200.0
CFG = DetectorsConfig()
N_WINDOW = int(np.ceil(CFG.stuck_window_s * RATE))


def _sample(k: int, gyro, acc) -> ImuSample:
    return ImuSample(k / RATE, np.asarray(gyro, float), np.asarray(acc, float))


def _feed(detector, samples, velocities, cmds=None):
    """Four IMU samples per tick (200 Hz IMU, 50 Hz control); the signs of every tick."""
    signs = []
    for i, v in enumerate(velocities):
        for sample in samples[4 * i : 4 * i + 4]:
            detector.observe(sample)
        cmd = cmds[i] if cmds is not None else v
        signs.append(detector.tick(v, cmd))
    return signs


def _accelerating(n_ticks: int, rate_mps2: float = 0.5) -> list[np.ndarray]:
    return [np.array([rate_mps2 * i / 50.0, 0.0, 0.0]) for i in range(n_ticks)]


def test_exact_repeats_while_the_base_accelerates_are_a_fault():
    frozen = [_sample(k, [0.01, 0.0, 0.002], [0.1, 0.0, 9.8]) for k in range(400)]
    signs = _feed(StuckImuDetector(CFG, RATE), frozen, _accelerating(100))
    first = next(i for i, s in enumerate(signs) if s)
    # Detected once the window is full and the velocity changed by the excitation threshold.
    n_excite = int(np.ceil(CFG.stuck_excitation_mps / (0.5 / 50.0))) + 1
    assert first <= max(N_WINDOW // 4, n_excite) + 1
    assert any("accelerometer frozen" in s for s in signs[first])
    assert any("gyro frozen" in s for s in signs[first])
    assert all(signs[first:])  # and it stays


def test_a_changing_command_alone_is_excitation():
    frozen = [_sample(k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]) for k in range(400)]
    still = [np.zeros(3)] * 100
    cmds = [np.array([0.0, 0.0, 0.5 * np.sin(i / 5.0)]) for i in range(100)]
    assert any(_feed(StuckImuDetector(CFG, RATE), frozen, still, cmds))


def test_frozen_readings_of_a_still_robot_are_not_a_fault():
    frozen = [_sample(k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]) for k in range(400)]
    assert not any(_feed(StuckImuDetector(CFG, RATE), frozen, [np.zeros(3)] * 100))


def test_a_noisy_sensor_is_never_frozen():
    rng = np.random.default_rng(5)
    noisy = [
        _sample(k, 0.002 * rng.standard_normal(3), [0, 0, 9.81] + 0.02 * rng.standard_normal(3))
        for k in range(2000)
    ]
    assert not any(_feed(StuckImuDetector(CFG, RATE), noisy, _accelerating(500)))


def test_one_change_restarts_the_window():
    base = [_sample(k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]) for k in range(400)]
    step = 4 * 20  # tick 20
    changed = [
        _sample(k, s.gyro_radps, s.acc_mps2 + (1e-6 if k >= step else 0.0))
        for k, s in enumerate(base)
    ]
    signs = _feed(StuckImuDetector(CFG, RATE), changed, _accelerating(100, 2.0))
    acc = [any("accelerometer" in x for x in s) for s in signs]
    assert acc[19]  # frozen before the change ...
    assert not any(acc[20 : 20 + N_WINDOW // 4 - 1])  # ... a fresh window after it ...
    assert acc[20 + N_WINDOW // 4]  # ... frozen again once it is full


def test_a_tolerance_turns_zero_variance_into_near_zero():
    rng = np.random.default_rng(1)
    tiny = [
        _sample(k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81] + 1e-7 * rng.standard_normal(3))
        for k in range(400)
    ]
    velocities = _accelerating(100)
    assert not any(
        any("accelerometer" in s for s in signs)
        for signs in _feed(StuckImuDetector(CFG, RATE), tiny, velocities)
    )
    loose = DetectorsConfig(stuck_acc_span_mps2=1e-5)
    assert any(
        any("accelerometer" in s for s in signs)
        for signs in _feed(StuckImuDetector(loose, RATE), tiny, velocities)
    )


def test_disabled_detectors_report_nothing():
    frozen = [_sample(k, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81]) for k in range(400)]
    off = DetectorsConfig(enabled=False)
    assert not any(_feed(StuckImuDetector(off, RATE), frozen, _accelerating(100)))


@pytest.mark.parametrize(
    ("pose", "velocity", "torso", "words"),
    [
        ([0, 0, np.nan], [0, 0, 0], None, "non-finite base state"),
        ([0, 0, 0], [np.inf, 0, 0], None, "non-finite base state"),
        ([0, 0, 0], [30.0, 0, 0], None, "base speed 30 m/s > 10 m/s"),
        ([0, 0, 0], [0, 0, 0], [0.0, 1.5, 0.0], "torso tilt 1.5 rad > 1 rad"),
        ([0, 0, 0], [0, 0, 0], [0.0, np.nan, 0.0], "non-finite torso"),
    ],
)
def test_divergence_names_the_value(pose, velocity, torso, words):
    what = DivergenceDetector(CFG).check(pose, velocity, torso)
    assert what is not None and words in what


def test_a_plausible_state_has_not_diverged():
    assert (
        DivergenceDetector(CFG).check([5.0, -3.0, 40.0], [0.8, 0.3, 2.0], [0.3, -0.3, 3.0]) is None
    )
