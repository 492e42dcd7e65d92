import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import ReferenceConfig
from dancempc.errors import ConfigError
from dancempc.reference import STEP_LIBRARY, build_reference


def _ref(**kw):
    return build_reference(ReferenceConfig.model_validate(kw))


def test_ccl_shape_and_timing():
    """CCL goes about 0.8 m forward and 0.6 m left in 6 s, from rest to rest."""
    ref = _ref(routine=[{"step": "CCL", "duration_s": 6.0}])
    assert ref.duration_s == pytest.approx(6.0)
    np.testing.assert_allclose(ref.pose(6.0)[:2], [0.8, 0.6], atol=1e-12)
    np.testing.assert_allclose(ref.velocity(0.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(ref.velocity(6.0), 0.0, atol=1e-12)
    np.testing.assert_allclose(ref.pose(ref.waypoint_times_s), ref.waypoints, atol=1e-12)


def test_ccr_mirrors_ccl():
    """CCR is CCL mirrored about the x axis."""
    left = _ref(routine=[{"step": "CCL", "duration_s": 6.0}])
    right = _ref(routine=[{"step": "CCR", "duration_s": 6.0}])
    t = np.linspace(0, 6, 31)
    np.testing.assert_allclose(right.pose(t)[:, 0], left.pose(t)[:, 0], atol=1e-12)
    np.testing.assert_allclose(right.pose(t)[:, 1], -left.pose(t)[:, 1], atol=1e-12)


def test_tempo_timing():
    """A step's duration is beats * 60 / tempo."""
    ref = _ref(routine=[{"step": "CCL"}, {"step": "CCR", "beats": 6}], tempo_bpm=90.0)
    np.testing.assert_allclose(ref.step_end_times_s, [2.0, 6.0], atol=1e-12)


def test_velocity_is_derivative_of_pose():
    """The spline velocity matches a central finite difference of the pose (1e-6)."""
    ref = _ref(routine=[{"step": "CCL"}, {"step": "NT"}, {"step": "CCR"}], tempo_bpm=87.0)
    t = np.linspace(0.1, ref.duration_s - 0.1, 40)
    h = 1e-5
    fd = (ref.pose(t + h) - ref.pose(t - h)) / (2 * h)
    np.testing.assert_allclose(ref.velocity(t), fd, atol=1e-6)


def test_routine_chains_steps_in_heading():
    """A step after a quarter turn is rotated into the new heading."""
    ref = _ref(routine=[{"step": "NT", "duration_s": 2}, {"step": "BACK", "duration_s": 2}])
    end_nt = ref.pose(2.0)
    delta = ref.pose(4.0)[:2] - end_nt[:2]
    heading = end_nt[2]
    back = STEP_LIBRARY["BACK"][-1]
    expected = np.array(
        [
            np.cos(heading) * back[0] - np.sin(heading) * back[1],
            np.sin(heading) * back[0] + np.cos(heading) * back[1],
        ]
    )
    np.testing.assert_allclose(delta, expected, atol=1e-12)


def test_unknown_step():
    """An unknown step name raises ConfigError naming the routine entry."""
    with pytest.raises(ConfigError) as info:
        _ref(routine=[{"step": "CCL"}, {"step": "TANGO"}])
    assert info.value.keys == ["reference.routine.1.step"]


_ROUTINES = [
    ReferenceConfig(routine=[{"step": s} for s in ("CCL", "NT", "CCR", "WHISK", "REST")]),
    ReferenceConfig(
        routine=[{"step": "CHASSE", "scale": 1.3}, {"step": "BACK", "beats": 2}],
        start_pose=(0.4, -1.2, 2.5),
    ),
]


@settings(max_examples=300, deadline=None)
@given(
    which=st.integers(0, len(_ROUTINES) - 1),
    fraction=st.one_of(
        st.floats(-0.5, 1.5, allow_nan=False),
        st.sampled_from([0.0, -0.0, 1.0]),
    ),
)
def test_scalar_path_is_scipys_bit_for_bit(which: int, fraction: float) -> None:
    """One time (the tick's path) gives exactly the bytes of scipy's array evaluation.

    Tolerance 0: the scalar path repeats scipy's sums in scipy's order, at any time, inside, at
    a waypoint (each waypoint time is also tried) or outside the routine (held / zero).
    """
    ref = build_reference(_ROUTINES[which])
    times = [fraction * ref.duration_s, *map(float, ref.waypoint_times_s)]
    for t in times:
        clipped = np.clip(np.array([t]), 0.0, ref.duration_s)
        inside = (t >= 0.0) & (t <= ref.duration_s)
        assert ref.pose(t).tobytes() == ref.pose(clipped)[0].tobytes(), t
        assert ref.velocity(t).tobytes() == (ref.velocity(clipped)[0] * inside).tobytes(), t
        assert ref.pose(t).shape == (3,)
    assert np.all(np.isnan(ref.pose(float("nan"))))  # a NaN time is not clipped to a pose


@settings(max_examples=50, deadline=None)
@given(which=st.integers(0, len(_ROUTINES) - 1), fraction=st.floats(-0.5, 1.5, allow_nan=False))
def test_a_pickled_reference_evaluates_the_same(which: int, fraction: float) -> None:
    """A reference sent to or from another process (pickled) gives the same bytes at any time,
    on the scalar path (keyed by its splines, which get new identities) and the array one."""
    import pickle

    ref = build_reference(_ROUTINES[which])
    copy = pickle.loads(pickle.dumps(ref))
    t = fraction * ref.duration_s
    for name in ("pose", "velocity", "acceleration"):
        a, b = getattr(ref, name), getattr(copy, name)
        assert a(t).tobytes() == b(t).tobytes(), (name, t)
        assert a(np.array([t, 0.0])).tobytes() == b(np.array([t, 0.0])).tobytes(), (name, t)


@settings(max_examples=200, deadline=None)
@given(
    which=st.integers(0, len(_ROUTINES) - 1),
    start=st.one_of(st.floats(-0.5, 1.5, allow_nan=False), st.sampled_from([0.0, -0.0, 1.0])),
    n=st.integers(0, 40),
    dt=st.sampled_from([0.001, 0.02, 0.1]),
    shuffle=st.booleans(),
)
def test_window_is_pose_and_velocity_bit_for_bit(
    which: int, start: float, n: int, dt: float, shuffle: bool
) -> None:
    """The MPC's horizon look-up (``window``) gives exactly the bytes of ``pose`` and
    ``velocity`` on the same times: inside the routine, across either end, unsorted, empty;
    tolerance 0."""
    ref = build_reference(_ROUTINES[which])
    times = start * ref.duration_s + dt * np.arange(n)
    if shuffle:
        times = np.random.default_rng(n).permutation(times)
    pose, vel = ref.window(times)
    assert pose.tobytes() == ref.pose(times).tobytes()
    assert vel.tobytes() == ref.velocity(times).tobytes()
    assert pose.shape == vel.shape == (n, 3)


def test_window_of_a_nan_time_is_nan() -> None:
    ref = build_reference(_ROUTINES[0])
    pose, vel = ref.window(np.array([0.5, float("nan")]))
    assert np.isfinite(pose[0]).all() and np.isnan(pose[1]).all() and np.isnan(vel[1]).all()


@settings(max_examples=300, deadline=None)
@given(
    n=st.integers(2, 40),
    seed=st.integers(0, 2**32 - 1),
    spread=st.sampled_from([1e-3, 1.0, 1e3]),
    extra=st.lists(
        st.one_of(st.floats(-2.0, 3.0, allow_nan=False), st.sampled_from([0.0, -0.0, 1.0])),
        max_size=8,
    ),
)
def test_spline_is_scipys_cubic_spline_bit_for_bit(n, seed, spread, extra) -> None:
    """The reference's clamped spline and its two derivatives are scipy's ``CubicSpline(...,
    bc_type="clamped")`` (an independent implementation, imported only here): the same
    coefficient bytes, and the same bytes of value at random times, at every knot, outside the
    knots (extrapolated) and at NaN; tolerance 0."""
    from scipy.interpolate import CubicSpline

    from dancempc.reference import clamped_cubic_spline

    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.uniform(0.01, 1.0, n) * spread) - rng.uniform(0.0, 1.0) * spread
    y = rng.normal(size=(n, 3)) * rng.choice([1e-6, 1.0, 1e4], size=3)
    ours, theirs = clamped_cubic_spline(x, y), CubicSpline(x, y, axis=0, bc_type="clamped")
    span = x[-1] - x[0]
    t = np.concatenate(
        [x, x[0] + span * rng.uniform(-0.2, 1.2, 30), x[0] + span * np.asarray(extra), [np.nan]]
    )
    for nu in (0, 1, 2):
        a = ours if nu == 0 else ours.derivative(nu)
        b = theirs if nu == 0 else theirs.derivative(nu)
        assert a.c.tobytes() == np.ascontiguousarray(b.c).tobytes(), nu
        assert a(t).tobytes() == b(t).tobytes(), nu
        assert a(t.reshape(-1, 1)).shape == b(t.reshape(-1, 1)).shape


def test_spline_rejects_bad_knots() -> None:
    from dancempc.reference import clamped_cubic_spline

    with pytest.raises(ValueError, match="strictly increasing"):
        clamped_cubic_spline(np.array([0.0, 1.0, 1.0]), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        clamped_cubic_spline(np.array([0.0, np.nan]), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="n >= 2"):
        clamped_cubic_spline(np.array([0.0]), np.zeros((1, 3)))
