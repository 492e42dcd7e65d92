"""The controller tick's Python-float fast paths give the numpy paths' values bit for bit.

The tick runs each of them once per tick (or per IMU sample) on three elements, where numpy's
per-call cost is most of the time (issue 13); the golden runs pin the closed loop, these pin
each function on values the runs never meet (NaN, infinities, signed zeros, the limits).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import detectors, safety
from dancempc.config import ForceMapConfig
from dancempc.estimation import deadband, deadband_vector
from dancempc.intent import ForceMap

SPECIAL = [0.0, -0.0, math.nan, math.inf, -math.inf, 5e-324, -5e-324, 0.05, -0.05]
component = st.one_of(st.floats(-2.0, 2.0), st.sampled_from(SPECIAL))
vector = st.lists(component, min_size=3, max_size=3)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Equal values, NaN where NaN, and the same sign bit of every non-NaN (so -0.0 != 0.0)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    nan = np.isnan(a)
    return (
        a.shape == b.shape
        and bool(np.array_equal(nan, np.isnan(b)))
        and bool(np.array_equal(a[~nan], b[~nan]))
        and bool(np.array_equal(np.signbit(a[~nan]), np.signbit(b[~nan])))
    )


@settings(max_examples=300, deadline=None)
@given(x=vector, p=st.lists(st.sampled_from([0.0, 0.01, 0.05, 1.0]), min_size=3, max_size=3))
def test_deadband_vector_is_deadband(x, p):
    for mode in ("zero", "shrink"):
        assert _same_bits(deadband_vector(np.array(x), p, mode), deadband(np.array(x), p, mode))


@settings(max_examples=300, deadline=None)
@given(x=vector, theta_max=st.sampled_from([0.05, 0.3, 10.0]))
def test_force_body_is_axis_force_of_pitch_minus_roll_twist(x, theta_max):
    fm = ForceMap(ForceMapConfig(theta_max_rad=theta_max))
    roll, pitch, twist = x
    expected = fm.axis_force(np.array([pitch, -roll, twist]))
    assert _same_bits(fm.force_body(np.array(x)), expected)


@settings(max_examples=200, deadline=None)
@given(x=vector)
def test_safety_vector_helpers_fast_path_equals_the_conversion(x):
    arr = np.array(x)
    as_list = list(x)  # takes the general conversion
    assert _same_bits(safety._as_vec3(arr), safety._as_vec3(as_list))
    peak_fast, peak_slow = safety._peak_abs(arr), safety._peak_abs(as_list)
    assert (math.isnan(peak_fast) and math.isnan(peak_slow)) or peak_fast == peak_slow
    assert detectors._floats(arr) == [float(v) for v in as_list] or any(map(math.isnan, x))


@settings(max_examples=300, deadline=None)
@given(
    values=st.lists(
        st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(SPECIAL)),
        min_size=0,
        max_size=80,
    )
)
def test_all_finite_is_isfinite_all(values):
    """``all_finite`` (a loop on a few numbers) is ``np.isfinite(a).all()``."""
    from dancempc.floats import all_finite, all_finite_list

    a = np.array(values, dtype=float)
    expected = bool(np.isfinite(a).all())
    assert all_finite(a) is expected
    assert all_finite(a.reshape(-1, 1)) is expected
    assert all_finite_list(values) is expected


@settings(max_examples=300, deadline=None)
@given(values=st.lists(component, min_size=1, max_size=8))
def test_peak_abs_is_numpy_abs_max(values):
    """``peak_abs`` is ``float(np.abs(a).max())``: the same value, NaN where NumPy gives NaN."""
    from dancempc.floats import peak_abs

    a = np.array(values, dtype=float)
    assert _same_bits(np.array(peak_abs(a)), np.array(float(np.abs(a).max())))


@settings(max_examples=300, deadline=None)
@given(theta=st.one_of(st.floats(-100.0, 100.0), st.sampled_from([0.0, -0.0, math.nan])), x=vector)
def test_rotation_is_the_nested_list_matrix(theta, x):
    """``rotation_world_to_body`` is the nested-list matrix: its bytes, its layout, and so the
    same products (NumPy's matmul takes the same path for the same layout)."""
    from dancempc.robot.drive import rotation_world_to_body

    c, s = math.cos(theta), math.sin(theta)
    expected = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    rot = rotation_world_to_body(theta)
    assert rot.flags.c_contiguous and rot.flags.writeable and rot.shape == (3, 3)
    assert _same_bits(rot, expected)
    v = np.array(x)
    with np.errstate(invalid="ignore"):  # inf * 0 in a product: NaN, on both sides
        assert _same_bits(rot @ v, expected @ v) and _same_bits(rot.T @ v, expected.T @ v)
    assert rotation_world_to_body(theta) is not rot  # a fresh array every call


@settings(max_examples=200, deadline=None)
@given(rows=st.lists(st.lists(component, min_size=6, max_size=6), min_size=1, max_size=6))
def test_range_is_the_comprehension(rows):
    """The stuck-IMU detector's running min/max (``map(min/max)``) keeps the bounds of the
    comparison form it replaced, ties (and so the signs of zeros) included."""
    rng = detectors._Range(6)
    lo, hi = [math.inf] * 6, [-math.inf] * 6
    for row in rows:
        rng.add(row)
        if all(map(math.isfinite, row)):
            lo = [v if v < b else b for v, b in zip(row, lo, strict=True)]
            hi = [v if v > b else b for v, b in zip(row, hi, strict=True)]
        assert _same_bits(np.array(rng.lo), np.array(lo))
        assert _same_bits(np.array(rng.hi), np.array(hi))
    assert _same_bits(
        np.array(rng.span()),
        np.array([h - m if h >= m else 0.0 for m, h in zip(lo, hi, strict=True)]),
    )


class _LoopRest:
    """RestDetector.step as it was before the unrolling (the reference)."""

    def __init__(self, det) -> None:
        self.d = det

    def step(self, gyr, acc, dt_s, base_still=True):
        d = self.d
        if d._gyr_lp is None:
            d._gyr_lp = list(gyr)
            if acc is not None:
                d._acc_lp = list(acc)
        al = d._alpha
        glp, alp = d._gyr_lp, d._acc_lp
        dg = 0.0
        for k in range(3):
            glp[k] += al * (gyr[k] - glp[k])
            dg += (gyr[k] - glp[k]) ** 2
        still = dg < d._th_g2 and max(abs(glp[0]), abs(glp[1]), abs(glp[2])) <= d._clip
        if acc is None or not base_still:
            still = False
        else:
            da = 0.0
            for k in range(3):
                alp[k] += al * (acc[k] - alp[k])
                da += (acc[k] - alp[k]) ** 2
            still = still and da < d._th_a2 and base_still
        d._rest_t = d._rest_t + dt_s if still else 0.0
        d.rest = d._rest_t >= d._min_t
        if d.rest:
            d.bias_radps = list(glp)
        return d.rest


small = st.one_of(st.floats(-0.05, 0.05), st.sampled_from([0.0, -0.0, math.nan, math.inf]))


@settings(max_examples=100, deadline=None)
@given(
    samples=st.lists(
        st.tuples(
            st.lists(small, min_size=3, max_size=3),
            st.one_of(st.none(), st.lists(small, min_size=3, max_size=3)),
            st.booleans(),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_rest_detector_unrolled_is_the_loop(samples):
    """The unrolled rest detector: the loop form's low-passes, rest flags and bias bit for bit
    (NaN and infinite readings, unusable accelerometer samples, a moving base)."""
    from dancempc.twist import RestDetector

    args = (0.005, 0.02, 0.03, 0.01, 0.5, 0.02)  # short times: rest is reached in a few samples
    new, old = RestDetector(*args), RestDetector(*args)
    ref = _LoopRest(old)
    for gyr, acc, still in samples:
        g = [v + 0.001 * k for k, v in enumerate(gyr)]
        a = None if acc is None else [acc[0], acc[1], 9.81 + acc[2]]
        assert new.step(list(g), a, 0.005, still) == ref.step(list(g), a, 0.005, still)
        for x, y in ((new._gyr_lp, old._gyr_lp), (new._acc_lp, old._acc_lp)):
            assert _same_bits(np.array(x), np.array(y))
        assert _same_bits(np.array(new.bias_radps), np.array(old.bias_radps))
        assert new._rest_t == old._rest_t or (math.isnan(new._rest_t) and math.isnan(old._rest_t))


@settings(max_examples=200, deadline=None)
@given(
    peak=st.floats(min_value=1.5, max_value=8.5),
    width=st.floats(min_value=1.0, max_value=5.0),
    height=st.floats(min_value=0.1, max_value=10.0),
)
def test_parabolic_peak_finds_a_parabola_s_vertex(peak, width, height):
    """Sampled on integers, a downward parabola's vertex is recovered exactly (to rounding,
    1e-9); at an end of the samples, or next to a non-finite one, the refinement is 0."""
    from dancempc.floats import parabolic_peak

    x = np.arange(11.0)
    corr = height - ((x - peak) / width) ** 2
    j, shift = parabolic_peak(corr)
    assert j == int(np.argmax(corr))
    assert j + shift == pytest.approx(peak, abs=1e-9)
    rising = np.arange(5.0)
    assert parabolic_peak(rising) == (4, 0.0)
    corr[j - 1] = math.nan
    assert parabolic_peak(corr)[1] == 0.0
