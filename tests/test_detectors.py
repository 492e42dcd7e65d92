"""Issue 15: the frozen-IMU and divergence detectors (dancempc/detectors.py)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from dancempc import simulate
from dancempc.cli import main
from dancempc.config import DetectorsConfig
from dancempc.detectors import DivergenceDetector, StuckImuDetector
from dancempc.errors import DivergenceError
from dancempc.types import ImuSample
from tests.conftest import EXPERIMENTS, experiment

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


@pytest.mark.parametrize("kind", ["linear", "pinocchio"])
def test_a_diverging_plant_stops_the_run_and_says_when(kind):
    config = experiment(
        "ccl_push",
        **{"plant.kind": kind, "duration_s": 2.0, "human.windows.0.magnitude_n": 10_000.0},
    )
    with pytest.raises(DivergenceError) as info:
        simulate.run(config)
    start = config.human.windows[0].start_s
    assert start < info.value.t_s < start + 0.5
    assert "diverged" in str(info.value)


def test_cli_reports_divergence_with_exit_2(tmp_path, capsys):
    data = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
    data.update({"plant": {"kind": "linear"}, "duration_s": 2.0})
    data["human"]["windows"][0]["magnitude_n"] = 10_000.0
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "the plant diverged at t = " in err and "Traceback" not in err
    assert not out.exists()


def test_the_shipped_experiments_raise_no_frozen_sign():
    """No false alarm on the normal scenarios (noise on, the base moving)."""
    for name in ("ccl_push", "strong_push"):
        run = simulate.run(experiment(name, **{"plant.kind": "linear", "duration_s": 3.0}))
        assert not [e for e in run.extras["safety_events"] if "frozen" in e.detail]


def test_without_the_detector_the_frozen_imu_goes_unnoticed():
    """The scenario of the issue: frozen IMU during a 300 N shove; only the detector sees it."""
    from dancempc.safety import parse_state

    config = experiment("faults/stuck_imu", **{"safety.detectors.enabled": False})
    run = simulate.run(config)
    modes = {
        parse_state(s)[0] for s, t in zip(run["safety_state"], run["t_s"], strict=True) if t > 1.0
    }
    assert modes == {"normal"}


def test_docs_list_every_detector_key_with_its_default():
    from tests.conftest import REPO

    text = (REPO / "docs" / "safety.md").read_text()
    for name in DetectorsConfig.model_fields:
        assert f"`{name}`" in text, name
    assert "0.2 s" in text and "0.02 m/s" in text and "0.1 rad/s" in text and "10 m/s" in text
