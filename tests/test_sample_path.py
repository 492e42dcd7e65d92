"""The compiled sample path (dancempc.sample_path) is the Python per-sample path.

The Python code (``AttitudeEstimator.update_values``, ``SafetySupervisor.observe_sample``,
``StuckImuDetector.observe_values``, as ``Controller.observe`` calls them) is the reference: the
same random sample sequences -- nominal samples, NaN and infinite values, saturated and rejected
ones, repeated, backward and late timestamps, a frozen reading, rests -- run through both, the
C path flushed at random points, leave every piece of state equal (to 1e-12; the C library's
``hypot`` may differ from CPython's in the last bit), under each configuration branch.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc import jit
from dancempc.config import DetectorsConfig, EstimatorConfig, SafetyConfig
from dancempc.detectors import StuckImuDetector
from dancempc.estimation import AttitudeEstimator
from dancempc.robot.drive import Drive
from dancempc.safety import SafetySupervisor
from dancempc.sample_path import SamplePath, make_sample_path
from tests.conftest import assert_same_log

pytestmark = pytest.mark.skipif(jit._compiler() is None, reason="no C compiler")

RATE_HZ = 200.0
DT = 1.0 / RATE_HZ
EXPERIMENT = "experiments/ccl_push.yaml"
PARTNER = "experiments/partners/default.yaml"  # partner following


def _parts(est_cfg: EstimatorConfig, det_cfg: DetectorsConfig) -> tuple[Any, Any, Any]:
    drive = Drive(cfg.load(EXPERIMENT).drive)
    return (
        AttitudeEstimator(est_cfg, DT),
        SafetySupervisor(SafetyConfig(detectors=det_cfg), drive, 0.02),
        StuckImuDetector(det_cfg, RATE_HZ),
    )


def _state(est: AttitudeEstimator, sup: SafetySupervisor, stuck: StuckImuDetector) -> list[Any]:
    """Everything the per-sample path changes, as a flat list."""
    roll, pitch, rest, ch = est._roll, est._pitch, est._rest, est._twist_channel
    h = sup._health
    out: list[Any] = [
        roll._angle, roll._bias, roll._p00, roll._p01, roll._p11, roll._k0, roll._k1,
        pitch._angle, pitch._bias, pitch._p00, pitch._p01, pitch._p11, pitch._k0, pitch._k1,
        est._t_last, est._twist, *est._last_rate, est._base_still, int(est._flags), est._count,
        est._initialised, *(rest._gyr_lp or [None] * 3), *rest._acc_lp, rest._rest_t, rest.rest,
        *rest.bias_radps, ch.twist_rad, ch._prev_rest, ch._zeroing,
        h.n_samples, h.n_usable, h.flags,
    ]  # fmt: skip
    for run, motion in ((stuck._acc_run, stuck._acc_motion), (stuck._gyro_run, stuck._gyro_motion)):
        out += [run.ref, run.count, motion.first, motion.dv, motion.dw]
    return out


def _read(est: AttitudeEstimator, sup: SafetySupervisor, stuck: StuckImuDetector) -> list[Any]:
    """What a controller tick reads of them."""
    h = sup._health
    out = [*est.angles_rad.tolist(), *est.bias_radps.tolist(), est.healthy]
    motion = np.full(3, 1e-3 * h.n_samples)  # a base that moves: the excursions grow
    out += [h.n_samples, h.n_usable, h.flags, stuck.tick(motion, -motion)]
    for run, motion in ((stuck._acc_run, stuck._acc_motion), (stuck._gyro_run, stuck._gyro_motion)):
        out += [run.ref, run.count, motion.first, motion.dv, motion.dw]
    return out


def _close(a: Any, b: Any) -> bool:
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b or abs(a - b) <= 1e-12 * max(1.0, abs(a), abs(b))
    return bool(a == b)


def _sequence(seed: int, n: int, faults: list[tuple[int, str]]) -> list[tuple[Any, ...]]:
    """Samples ``(t, gyro, acc, yaw rate, base accel)``: upright, noisy, still or moving."""
    rng = np.random.default_rng(seed)
    out = []
    t = 0.0
    still = bool(rng.integers(2))
    for _ in range(n):
        if rng.random() < 0.02:
            still = not still
        noise = 1e-4 if still else 0.05
        t += DT * (1.0 + (0.0 if still else 0.02 * rng.standard_normal()))
        gyro = rng.standard_normal(3) * noise
        acc = np.array([0.0, 0.0, 9.81]) + rng.standard_normal(3) * noise * 10.0
        yaw = 0.0 if still else float(rng.standard_normal() * 0.2)
        base = np.zeros(3) if still else rng.standard_normal(3) * 0.3
        out.append([t, gyro, acc, yaw, base])
    for i, kind in faults:
        s = out[i % n]
        if kind == "nan_gyro":
            s[1] = s[1].copy()
            s[1][i % 3] = math.nan
        elif kind == "inf_acc":
            s[2] = s[2].copy()
            s[2][i % 3] = math.inf
        elif kind == "saturated":
            s[1] = np.array([40.0, 0.0, 0.0])
        elif kind == "rejected_acc":
            s[2] = np.array([0.0, 0.0, 2000.0])
        elif kind == "nan_yaw":
            s[3] = math.nan
        elif kind == "big_yaw":
            s[3] = 1e3
        elif kind == "repeat_t" and i % n:
            s[0] = out[i % n - 1][0]
        elif kind == "backward_t" and i % n:
            s[0] = out[i % n - 1][0] - DT
        elif kind == "late_t":
            for later in out[i % n :]:
                later[0] += 1.7 * DT if i % 2 else 10.0 * DT
        elif kind == "nan_t":
            s[0] = math.nan
        elif kind == "frozen":
            for k in range(i % n, min(n, i % n + 40)):
                out[k][1], out[k][2] = out[i % n][1], out[i % n][2]
    return [tuple(s) for s in out]


FAULTS = [
    "nan_gyro", "inf_acc", "saturated", "rejected_acc", "nan_yaw", "big_yaw", "repeat_t",
    "backward_t", "late_t", "nan_t", "frozen",
]  # fmt: skip


def _python_observe(
    parts: tuple[Any, Any, Any], sample: tuple[Any, ...], offset: tuple[float, ...] = (0, 0, 0)
) -> None:
    """``Controller.observe``'s Python path, the gyro ``offset`` subtracted."""
    est, sup, stuck = parts
    t, g, a, yaw, base = sample
    gx, gy, gz = g.tolist()
    ax, ay, az = a.tolist()
    ox, oy, oz = offset
    flags = est.update_values(t, gx - ox, gy - oy, gz - oz, ax, ay, az, yaw, base)
    sup.observe_sample(flags)
    stuck.observe_values(ax, ay, az, gx, gy, gz)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(1, 400),
    faults=st.lists(st.tuples(st.integers(0, 10_000), st.sampled_from(FAULTS)), max_size=8),
    flush_every=st.integers(1, 9),
    euler=st.booleans(),
    self_motion=st.booleans(),
    robot_aware=st.booleans(),
    leak=st.sampled_from([None, 2.0]),
    rezero=st.booleans(),
    detectors=st.booleans(),
)
def test_compiled_path_is_the_python_path(
    seed: int,
    n: int,
    faults: list[tuple[int, str]],
    flush_every: int,
    euler: bool,
    self_motion: bool,
    robot_aware: bool,
    leak: float | None,
    rezero: bool,
    detectors: bool,
) -> None:
    est_cfg = EstimatorConfig(
        euler_rates=euler,
        self_motion_compensation=self_motion,
        robot_aware_rest=robot_aware,
        twist_leak_time_constant_s=leak,
        twist_rezero=rezero,
        vqf={"rest_min_t_s": 0.05},  # rests within the short sequences
    )
    det_cfg = DetectorsConfig(enabled=detectors)
    reference, compiled = _parts(est_cfg, det_cfg), _parts(est_cfg, det_cfg)
    path = SamplePath(*compiled, capacity=7)  # also a flush forced by a full buffer
    offset = (0.003, -0.002, 0.001) if seed % 2 else (0.0, 0.0, 0.0)
    path.set_gyro_offset(offset)
    logging.disable(logging.WARNING)  # the resets' warnings, from both paths
    try:
        for i, sample in enumerate(_sequence(seed, n, faults)):
            _python_observe(reference, sample, offset)
            t, g, a, yaw, base = sample
            path.add(float(t), g.tolist(), a.tolist(), yaw, base.tolist())
            if (i + 1) % flush_every == 0:
                path.flush()
                assert path.pending == 0
                # what a tick reads is in the objects after every flush
                assert _close(_read(*reference), _read(*compiled)), i
                if i % 3 == 0:  # the whole state, then the Python code changes it
                    path.sync()
                    assert _close(_state(*reference), _state(*compiled)), i
                    sample = _sequence(seed + 1, 1, [])[0]
                    sample = (sample[0] + (reference[0]._t_last or 0.0), *sample[1:])
                    _python_observe(reference, sample, offset)
                    _python_observe(compiled, sample, offset)
        path.flush()
        path.sync()
    finally:
        logging.disable(logging.NOTSET)
    assert _close(_state(*reference), _state(*compiled))
    ref_est, cmp_est = reference[0], compiled[0]
    assert _close(ref_est.angles_rad.tolist(), cmp_est.angles_rad.tolist())
    assert ref_est.healthy == cmp_est.healthy


def test_the_usual_samples_run_in_c() -> None:
    """On clean samples the C code runs all but the first (which initialises the filters);
    with faults, all but those that need a flag (and agrees with Python on all)."""
    parts = _parts(EstimatorConfig(), DetectorsConfig())
    path = SamplePath(*parts)
    for t, g, a, yaw, base in _sequence(3, 50, []):
        path.add(t, g.tolist(), a.tolist(), yaw, base.tolist())
    path.flush()
    assert path.n_compiled == 49
    n = 3000
    faults = [(97 * k, FAULTS[k % len(FAULTS)]) for k in range(30)]
    reference = _parts(EstimatorConfig(), DetectorsConfig())
    compiled = _parts(EstimatorConfig(), DetectorsConfig())
    path = SamplePath(*compiled)
    logging.disable(logging.WARNING)
    try:
        for i, sample in enumerate(_sequence(4, n, faults)):
            _python_observe(reference, sample)
            t, g, a, yaw, base = sample
            path.add(t, g.tolist(), a.tolist(), yaw, base.tolist())
            if i % 4 == 3:
                path.flush()
        path.flush()
        path.sync()
    finally:
        logging.disable(logging.NOTSET)
    assert _close(_state(*reference), _state(*compiled))
    assert compiled[1]._health.n_samples == n
    assert 0.95 * n < path.n_compiled < n - 20  # the faults ran through the Python code


def _controller(mode: str) -> Any:
    from dancempc.controller import Controller
    from dancempc.simulate import make_plant

    config = cfg.load(EXPERIMENT).with_updates(
        {"corrector.mode": "paper", "control.compiled": mode}
    )
    plant = make_plant(config, np.random.default_rng(config.seed))
    ctl = Controller(config, plant)
    plant.reset(ctl.reference.start_pose)
    zero = np.zeros(3)
    while not ctl.calibrate(plant.step(zero, zero, config.dt_s)):
        pass
    return config, plant, ctl


def test_controller_reads_flush_the_buffer() -> None:
    """``Controller.estimator`` and ``.supervisor`` see every sample observed so far."""
    _, plant_p, python = _controller("python")
    config, plant_c, compiled = _controller("compiled")
    assert python._samples is None and compiled._samples is not None
    push = np.array([0.0, 0.3, 0.0])
    for _ in range(3):
        for s_p, s_c in zip(
            plant_p.step(push, np.zeros(3), config.dt_s),
            plant_c.step(push, np.zeros(3), config.dt_s),
            strict=True,
        ):
            python.observe(s_p)
            compiled.observe(s_c)
        assert compiled._samples.pending > 0
        assert _close(python.estimator.angles_rad.tolist(), compiled.estimator.angles_rad.tolist())
        assert compiled._samples.pending == 0
        h_p, h_c = python.supervisor._health, compiled.supervisor._health
        assert (h_p.n_samples, h_p.n_usable, h_p.flags) == (h_c.n_samples, h_c.n_usable, h_c.flags)


def test_closed_loop_paper_and_mpc_agree() -> None:
    """A whole run's log, ``control.compiled`` against Python (the sample path and the tick
    front; paper and MPC mode, and partner following: the sample path only)."""
    from dancempc.simulate import run

    for path, mode in ((EXPERIMENT, "paper"), (EXPERIMENT, "mpc"), (PARTNER, "mpc")):
        base = cfg.load(path).with_updates(
            {"corrector.mode": mode, "imu.dropout_probability": 0.05}
        )
        runs = [
            run(base.with_updates({"control.compiled": path})) for path in ("python", "compiled")
        ]
        assert_same_log(*runs)


def test_modes_and_fallback(monkeypatch: pytest.MonkeyPatch) -> None:
    parts = _parts(EstimatorConfig(), DetectorsConfig())
    assert make_sample_path("python", *parts) is None
    assert isinstance(make_sample_path("auto", *parts), SamplePath)
    with pytest.raises(ValueError, match="compiled must be"):
        make_sample_path("fast", *parts)
    monkeypatch.setattr(jit, "_compiler", lambda: None)
    monkeypatch.setenv("DANCEMPC_JIT_DIR", "/nonexistent/dancempc-jit")  # not the cached one
    assert make_sample_path("auto", *parts) is None  # the Python path, logged
    with pytest.raises(RuntimeError, match="no C compiler"):
        make_sample_path("compiled", *parts)


@settings(max_examples=60, deadline=None)
@given(
    kinds=st.lists(
        st.sampled_from(["array", "array", "list", "float32", "shape4", "int_t"]),
        min_size=1,
        max_size=12,
    )
)
def test_add_sample_is_add_of_its_floats(kinds: list[str]) -> None:
    """``add_sample`` buffers what ``add`` of the sample's floats buffers, and refuses (False,
    nothing buffered) a sample whose vectors are not float64 (3,) arrays."""
    from dancempc.types import ImuSample

    by_add, by_sample = (SamplePath(*_parts(EstimatorConfig(), DetectorsConfig())) for _ in "ab")
    for k, kind in enumerate(kinds):
        g, a, b = np.array([0.01, -0.02, 0.03]) * k, np.array([0.1, 0.2, 9.8]), np.zeros(3)
        t: Any = 0.002 * k if kind != "int_t" else k
        vectors: list[Any] = [g, a, b]
        if kind == "list":
            vectors[k % 3] = vectors[k % 3].tolist()
        elif kind == "float32":
            vectors[k % 3] = vectors[k % 3].astype(np.float32)
        elif kind == "shape4":
            vectors[k % 3] = np.append(vectors[k % 3], 0.0)
        sample = ImuSample(t, vectors[0], vectors[1], 0.5 * k, vectors[2])
        fits = kind in ("array", "int_t")
        assert by_sample.add_sample(sample) is fits
        if fits:
            by_add.add(float(t), g.tolist(), a.tolist(), 0.5 * k, b.tolist())
        assert list(by_sample._rows) == list(by_add._rows) and by_sample._n == by_add._n
