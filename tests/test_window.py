"""The compiled reference window (dancempc.correctors.window) is Reference.window's bytes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import jit
from dancempc.config import ReferenceConfig
from dancempc.correctors.window import CompiledWindow
from dancempc.reference import build_reference

pytestmark = pytest.mark.skipif(jit._compiler() is None, reason="no C compiler")

ROUTINES = (
    [{"step": "CCL", "duration_s": 6.0}],
    [{"step": "CCL"}, {"step": "CCR", "beats": 6}, {"step": "CCL", "scale": 0.5}],
)


def _window(routine: list[dict], n: int, dt: float) -> tuple[object, CompiledWindow]:
    ref = build_reference(ReferenceConfig.model_validate({"routine": routine}))
    pose, vel = np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    return ref, CompiledWindow(ref, dt * np.arange(n), pose, vel)


@settings(max_examples=60, deadline=None)
@given(
    routine=st.sampled_from(range(len(ROUTINES))),
    n=st.integers(1, 60),
    dt=st.sampled_from([0.001, 0.02, 0.1, 0.37]),
    t=st.one_of(
        st.floats(-2.0, 30.0, allow_nan=False),  # inside, straddling both ends, outside
        st.sampled_from([0.0, 6.0, -0.0, math.nan, math.inf, -math.inf, 1e300]),
    ),
)
def test_bytes_of_the_numpy_window(routine: int, n: int, dt: float, t: float) -> None:
    """Tolerance 0 (NaN where NumPy gives NaN), at any time: inside the routine, at its ends,
    straddling them (clipped times, zero velocity outside), NaN and infinite times."""
    ref, window = _window(ROUTINES[routine], n, dt)
    window(t)
    pose, vel = ref.window(t + window.offsets)
    np.testing.assert_array_equal(window.pose, pose)
    np.testing.assert_array_equal(window.vel, vel)
    # and the signs of zeros (a velocity times 0.0 outside the routine is -0.0 when negative)
    np.testing.assert_array_equal(np.signbit(window.vel), np.signbit(vel))


def test_writes_into_views() -> None:
    """The window lands in the caller's arrays, e.g. slices of one buffer, and nowhere else."""
    ref = build_reference(ReferenceConfig.model_validate({"routine": list(ROUTINES[0])}))
    n = 26
    buf = np.full(3 + 6 * n + 2, -7.0)
    pose = buf[3 : 3 + 3 * n].reshape(n, 3)
    vel = buf[3 + 3 * n : 3 + 6 * n].reshape(n, 3)
    window = CompiledWindow(ref, 0.02 * np.arange(n), pose, vel)
    window(2.5)
    expected = ref.window(2.5 + 0.02 * np.arange(n))
    np.testing.assert_array_equal(pose, expected[0])
    np.testing.assert_array_equal(vel, expected[1])
    assert (buf[:3] == -7.0).all() and (buf[-2:] == -7.0).all()


def test_bad_arrays() -> None:
    ref = build_reference(ReferenceConfig.model_validate({"routine": list(ROUTINES[0])}))
    with pytest.raises(ValueError, match="pose must be a C-contiguous"):
        CompiledWindow(ref, np.zeros(4), np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="vel must be a C-contiguous"):
        CompiledWindow(ref, np.zeros(4), np.zeros((4, 3)), np.zeros((3, 4)).T)
