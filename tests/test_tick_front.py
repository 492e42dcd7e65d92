"""The compiled tick front (dancempc.tick_front) is Controller.tick's Python code.

The reference is the Python code's own calls (``Calibration.relative``, the self-motion tilt,
``deadband_vector``, ``ForceMap.force_body``, the spring law, ``IntentGate.update``,
``Admittance.step``, the world frame): sequences of angles held at levels around the dead-band
and the gate's thresholds (so that every gate transition happens), with NaN, infinities and
signed zeros, under both dead-band modes, with and without a tilt, agree at 1e-12 (NumPy's 3x3
products may round differently in the last bit) and leave the gate and the admittance in the
same state.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc import jit
from dancempc.config import AdmittanceConfig, ForceMapConfig, GateConfig
from dancempc.estimation import deadband_vector
from dancempc.intent import Admittance, ForceMap, IntentGate
from dancempc.robot.drive import rotation_world_to_body
from dancempc.tick_front import TickFront

pytestmark = pytest.mark.skipif(jit._compiler() is None, reason="no C compiler")

DT = 0.02
LEVELS = [0.0, -0.0, 0.004, -0.004, 0.012, -0.03, 0.05, -0.08, 0.3, math.nan, math.inf, -math.inf]


def _close(a: Any, b: Any) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    nan = np.isnan(a)
    return bool(
        a.shape == b.shape
        and np.array_equal(nan, np.isnan(b))
        and np.allclose(a[~nan], b[~nan], rtol=1e-12, atol=1e-12)
    )


def _python(
    parts: tuple[Any, ...],
    angles: np.ndarray,
    tilt: np.ndarray | None,
    vx: float,
    vy: float,
    theta: float,
) -> tuple[Any, ...]:
    """Controller.tick's Python code, partner following off."""
    baseline, thresholds, mode, force_map, spring, gate, adm = parts
    relative = np.asarray(angles, dtype=float) - baseline
    if tilt is not None:
        relative = relative - tilt
    relative = deadband_vector(relative, thresholds, mode)
    force_est = force_map.force_body(relative)
    with np.errstate(invalid="ignore"):  # (inf * 0 in the products: NaN, as in C)
        force_spring = spring @ relative
    speed = float(np.hypot(vx, vy))
    accepted, active = gate.update(force_est, speed, DT)
    qh_body = adm.step(accepted)
    with np.errstate(invalid="ignore"):
        qh_world = rotation_world_to_body(theta).T @ qh_body
    return relative, force_est, force_spring, accepted, active, qh_body, qh_world, speed


def _pair(mode: str, tilt: bool, dwell: float) -> tuple[tuple[Any, ...], tuple[Any, ...], Any]:
    rng = np.random.default_rng(1)
    spring = rng.normal(size=(3, 3)) * 50.0
    thresholds = [0.003, 0.005, 0.01]
    gate_cfg = GateConfig(dwell_static_s=dwell, dwell_moving_s=dwell / 2, dwell_twist_s=dwell)
    out = []
    for _ in range(2):
        out.append(
            (
                np.array([0.01, -0.02, 0.005]),
                thresholds,
                mode,
                ForceMap(ForceMapConfig()),
                spring,
                IntentGate(gate_cfg),
                Admittance(AdmittanceConfig(), DT),
            )
        )
    ref, cmp_ = out
    front = TickFront(thresholds, mode, cmp_[3], spring, cmp_[5], cmp_[6], tilt, DT)
    front.use_baseline(cmp_[0])
    return ref, cmp_, front


@settings(max_examples=150, deadline=None)
@given(
    runs=st.lists(
        st.tuples(
            st.lists(st.sampled_from(LEVELS), min_size=3, max_size=3),
            st.integers(1, 30),
            st.sampled_from([0.0, 0.01, 0.3]),
        ),
        min_size=1,
        max_size=12,
    ),
    mode=st.sampled_from(["zero", "shrink"]),
    tilt=st.booleans(),
    dwell=st.sampled_from([0.0, 0.02, 0.1, 0.35]),
    theta=st.floats(-4.0, 4.0),
)
def test_front_is_the_python_code(
    runs: list[tuple[list[float], int, float]], mode: str, tilt: bool, dwell: float, theta: float
) -> None:
    ref, cmp_, front = _pair(mode, tilt, dwell)
    tilt_vec = np.array([0.001, -0.002, 0.0005]) if tilt else None
    for level, n, speed in runs:
        angles = np.array(level) + ref[0]  # relative angles at the level
        for _ in range(n):
            expected = _python(ref, angles, tilt_vec, speed, 0.0, theta)
            got = front.step(angles, tilt_vec, speed, 0.0, theta)
            for e, g in zip(expected, got, strict=True):
                assert _close(e, g), (expected, got)
            assert got[4].dtype == bool
            assert ref[5]._state == cmp_[5]._state
            assert _close(ref[5]._dwell_s, cmp_[5]._dwell_s)
            assert _close(ref[6]._velocity, cmp_[6]._velocity)


def test_every_gate_state_is_reached() -> None:
    """The levels and dwells above reach IDLE, DWELL and ACTIVE (the test sees each branch)."""
    ref, cmp_, front = _pair("zero", False, 0.1)
    seen = set()
    angles0 = ref[0]
    for level, n in (([0.0, 0.3, 0.0], 3), ([0.0, 0.3, 0.0], 10), ([0.0, 0.0, 0.0], 2)):
        for _ in range(n):
            front.step(np.array(level) + angles0, None, 0.0, 0.0, 0.0)
            seen.update(cmp_[5]._state)
    assert seen == {0, 1, 2}


def test_following_keeps_the_python_code() -> None:
    """With partner following the controller has no front (its forces are the Python code's)."""
    from dancempc.controller import Controller
    from dancempc.simulate import make_plant

    for path, front in (
        ("experiments/partners/default.yaml", False),
        ("experiments/ccl_push.yaml", True),
    ):
        config = cfg.load(path).with_updates({"control.compiled": "compiled"})
        ctl = Controller(config, make_plant(config, np.random.default_rng(0)))
        assert (ctl._front is not None) is front, path


@settings(max_examples=100, deadline=None)
@given(
    ticks=st.lists(
        st.tuples(
            st.lists(st.sampled_from(LEVELS[:9]), min_size=3, max_size=3),
            st.one_of(st.none(), st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3)),
            st.floats(-4.0, 4.0),
        ),
        min_size=1,
        max_size=25,
    ),
    mode=st.sampled_from(["zero", "shrink"]),
)
def test_front_with_its_self_motion_is_the_python_code(
    ticks: list[tuple[list[float], list[float] | None, float]], mode: str
) -> None:
    """A front that keeps the self-motion model (``motion``): the model advanced by the world
    acceleration at the heading (``SelfMotionModel.step(rot @ accel)``; None: not advanced),
    then its tilt subtracted, as the Python code does; the model's state is the front's."""
    from dancempc.selfmotion import SelfMotionModel

    rng = np.random.default_rng(2)
    a_c = np.zeros((6, 6))
    a_c[:3, 3:] = np.eye(3)
    a_c[3:, :3] = -np.diag([40.0, 35.0, 20.0])
    a_c[3:, 3:] = -np.diag([2.0, 2.5, 1.0]) + 0.1 * rng.normal(size=(3, 3))
    b_c = np.zeros((6, 3))
    b_c[3:, :] = rng.normal(size=(3, 3))
    ref, cmp_, _ = _pair(mode, True, 0.02)
    model_ref, model_cmp = SelfMotionModel(a_c, b_c, DT), SelfMotionModel(a_c, b_c, DT)
    front = TickFront(cmp_[1], mode, cmp_[3], cmp_[4], cmp_[5], cmp_[6], True, DT, motion=model_cmp)
    front.use_baseline(cmp_[0])
    for level, accel, theta in ticks:
        angles = np.array(level) + ref[0]
        if accel is not None:
            model_ref.step(rotation_world_to_body(theta) @ np.array(accel))
        expected = _python(ref, angles, model_ref.tilt_rad, 0.1, 0.0, theta)
        got = front.step_views(
            angles, None, 0.1, 0.0, theta, None if accel is None else tuple(accel)
        )
        got_as_step = (*got[:5], *got[6:])
        for e, g in zip(expected[:7], got_as_step, strict=True):
            assert _close(e, g), (expected, got)
        assert _close(got[5], got[4].astype(float))
        assert _close(model_cmp.tilt_rad, model_ref.tilt_rad)
        assert _close(model_cmp._x, model_ref._x)
        assert ref[5]._state == cmp_[5]._state
        assert _close(ref[6]._velocity, cmp_[6]._velocity)
    model_cmp.reset()
    assert not front.io[44:50].any()  # the model's state is the front's
