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
@given(
    rows=st.lists(
        st.tuples(st.lists(component, min_size=6, max_size=6), st.booleans()),
        min_size=1,
        max_size=8,
    )
)
def test_excursion_is_the_brute_force_distance(rows):
    """The stuck-IMU detector's excitation (the largest planar distance and yaw-rate change,
    measured or commanded, from the first finite values after a reset) equals the brute-force
    maximum over the rows, across resets."""
    exc = detectors._Excursion()
    seen: list[list[float]] = []
    for row, reset in rows:
        if reset:
            exc.reset()
            seen = []
        if all(map(math.isfinite, row)):
            exc.add_finite(list(row))
            seen.append(list(row))
        f = seen[0] if seen else None
        dv = max(
            (max(math.hypot(r[0] - f[0], r[1] - f[1]), math.hypot(r[3] - f[3], r[4] - f[4]))
             for r in seen), default=0.0,
        ) if f else 0.0  # fmt: skip
        dw = max(
            (max(abs(r[2] - f[2]), abs(r[5] - f[5])) for r in seen), default=0.0
        ) if f else 0.0  # fmt: skip
        assert exc.dv == dv and exc.dw == dw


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


# ---------------------------------------------------------------- the per-sample and tick floats

reading = st.one_of(
    st.floats(-2.0, 2.0),
    st.floats(-2.0, 2.0),
    st.floats(-2.0, 2.0),
    st.sampled_from([0.0, -0.0, math.nan, math.inf, 40.0, 1e6, -1e308]),
)
triple = st.lists(reading, min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(
    samples=st.lists(
        st.tuples(triple, triple, reading, triple, st.sampled_from([0.005, 0.0, -0.01, 0.2])),
        min_size=1,
        max_size=30,
    ),
    offset=st.lists(st.floats(-0.05, 0.05), min_size=3, max_size=3),
    compensate=st.booleans(),
    aware=st.booleans(),
)
def test_estimator_update_values_is_update_of_the_offset_sample(samples, offset, compensate, aware):
    """The controller's per-sample path (the gyro offset subtracted from the floats, then
    ``update_values``) leaves the estimator where the array form it replaced does (the offset
    removed from the array, the base's planar acceleration subtracted as an array): the same angles,
    bias, flags and health, bit for bit (NaN, infinite, impossible readings, repeated, backwards
    and long intervals, with and without self-motion compensation)."""
    from dancempc.config import EstimatorConfig
    from dancempc.estimation import AttitudeEstimator, base_still, planar_acceleration
    from dancempc.floats import three_floats

    cfg = EstimatorConfig.model_validate(
        {"self_motion_compensation": compensate, "robot_aware_rest": aware}
    )
    by_arrays, by_values = AttitudeEstimator(cfg, 0.005), AttitudeEstimator(cfg, 0.005)
    offset_array = np.array(offset)
    ox, oy, oz = three_floats(offset_array)
    t = 0.0
    for gyro, acc, yaw, base_acc, dt in samples:
        t += dt
        g = np.array(gyro) * 0.01
        a = np.array([acc[0], acc[1], 9.81 + acc[2]])
        b = np.array(base_acc) * 0.01
        with np.errstate(invalid="ignore", over="ignore"):
            # the array form (update before it took floats, after _GyroZero.apply)
            g_arr = g - offset_array
            a_arr = a - planar_acceleration(b) if compensate else a  # (ax, ay), not alpha
            by_arrays._base_still = not aware or base_still(yaw, b)
            expected_flags = by_arrays._step(t, *g_arr.tolist(), *a_arr.tolist(), float(yaw))
        gx, gy, gz = three_floats(g)
        ax, ay, az = three_floats(a)
        flags = by_values.update_values(t, gx - ox, gy - oy, gz - oz, ax, ay, az, yaw, b)
        assert flags == expected_flags == by_values.last_flags
        assert _same_bits(by_values.angles_rad, by_arrays.angles_rad)
        assert _same_bits(by_values.bias_radps, by_arrays.bias_radps)
        assert by_values.healthy == by_arrays.healthy


@settings(max_examples=100, deadline=None)
@given(samples=st.lists(st.tuples(triple, triple), min_size=1, max_size=40), repeat=st.booleans())
def test_stuck_detector_observe_values_is_observe(samples, repeat):
    """``observe_values`` (the sample's floats) moves the frozen-run counts, references and
    excitation ranges as ``observe`` of the sample does (repeated and non-finite readings)."""
    from dancempc.config import DetectorsConfig
    from dancempc.types import ImuSample

    cfg = DetectorsConfig()
    by_sample, by_values = (
        detectors.StuckImuDetector(cfg, 200.0),
        detectors.StuckImuDetector(cfg, 200.0),
    )
    for k, (acc, gyro) in enumerate(samples):
        if repeat and k % 3:
            acc, gyro = samples[0]  # frozen runs
        by_sample.observe(ImuSample(0.005 * k, np.array(gyro), np.array(acc), 0.0))
        by_values.observe_values(*acc, *gyro)
        motion = np.array([0.1 * k, 0.0, 0.0, 0.0, 0.0, 0.01 * k])
        assert by_sample.tick(motion[:3], motion[3:]) == by_values.tick(motion[:3], motion[3:])
        for a, b in (
            (by_sample._acc_run, by_values._acc_run),
            (by_sample._gyro_run, by_values._gyro_run),
        ):
            assert a.count == b.count
            assert _same_bits(np.array(a.ref or ()), np.array(b.ref or ()))
        for a, b in ((by_sample._acc_motion, by_values._acc_motion),):
            assert (a.first, a.dv, a.dw) == (b.first, b.dv, b.dw)


@settings(max_examples=200, deadline=None)
@given(
    forces=st.lists(triple, min_size=1, max_size=20),
    damping=st.one_of(st.none(), st.floats(1.0, 500.0)),
)
def test_admittance_floats_are_the_array_update(forces, damping):
    """``Admittance.step`` on floats is ``a v + (1 - a) F / D`` on arrays, bit for bit, also
    after a change of the planar damping (NaN and infinite forces included)."""
    from dancempc.config import AdmittanceConfig
    from dancempc.intent import Admittance

    adm = Admittance(AdmittanceConfig(), 0.02)
    if damping is not None:
        adm.set_planar_damping(damping)
    v = np.zeros(3)
    for f in forces:
        force = np.array(f)
        with np.errstate(invalid="ignore", over="ignore"):
            v = adm._a * v + (1.0 - adm._a) * force / adm.damping
            out = adm.step(force)
        assert _same_bits(out, v)
        assert _same_bits(adm.velocity_body, v)


@settings(max_examples=200, deadline=None)
@given(forces=st.lists(triple, min_size=1, max_size=20), speed=st.sampled_from([0.0, 0.5]))
def test_gate_accepts_the_array_where(forces, speed):
    """The gate's accepted force is ``np.where(active, force, 0.0)`` of its active flags."""
    from dancempc.config import GateConfig
    from dancempc.intent import IntentGate

    gate = IntentGate(GateConfig())
    for f in forces:
        force = np.array(f) * 0.5
        accepted, active = gate.update(force, speed, 0.05)
        assert active.dtype == bool and _same_bits(active, gate.active)
        assert _same_bits(accepted, np.where(active, force, 0.0))


@settings(max_examples=300, deadline=None)
@given(values=st.lists(component, min_size=1, max_size=8))
def test_peak_abs_list_is_numpy_abs_max(values):
    """``peak_abs_list`` is ``float(np.abs(np.array(values)).max())``, NaN and inf included."""
    from dancempc.floats import peak_abs_list

    expected = float(np.abs(np.array(values, dtype=float)).max())
    assert _same_bits(np.array(peak_abs_list(values)), np.array(expected))


@settings(max_examples=200, deadline=None)
@given(
    which=st.integers(0, 1),
    t=st.one_of(st.floats(-5.0, 30.0), st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf])),
)
def test_reference_pose_velocity_is_pose_and_velocity(which, t):
    """``Reference.pose_velocity`` (the tick's one interval search) gives the bytes of ``pose``
    and ``velocity`` at any time: inside, outside (held / zero), at a waypoint, not finite."""
    from dancempc.config import ReferenceConfig
    from dancempc.reference import build_reference

    ref = build_reference(
        ReferenceConfig(routine=[{"step": s} for s in ("CCL", "NT", "WHISK")])
        if which == 0
        else ReferenceConfig(routine=[{"step": "CHASSE", "scale": 1.3}], start_pose=(0.4, -1, 2))
    )
    for time_s in (t, *map(float, ref.waypoint_times_s)):
        pose, vel = ref.pose_velocity(time_s)
        assert _same_bits(pose, ref.pose(time_s)) and _same_bits(vel, ref.velocity(time_s))
        assert pose.shape == vel.shape == (3,)


@settings(max_examples=100, deadline=None)
@given(
    ticks=st.lists(
        st.tuples(
            st.one_of(st.floats(-4.0, 4.0), st.just(math.nan)), vector, vector, st.booleans()
        ),
        min_size=1,
        max_size=12,
    )
)
def test_supervisor_given_the_rotation_decides_as_without(ticks):
    """``SafetyInput.rot_world_to_body`` / ``jacobian_world`` (the controller's, at the heading)
    change no decision: the same commands, wheels, modes and events as the supervisor's own
    (a rotation at a non-finite heading is not used: the supervisor's heading is then 0)."""
    from dancempc.config import DriveConfig, SafetyConfig
    from dancempc.robot.drive import Drive, rotation_world_to_body

    drive = Drive(DriveConfig())
    own, given_ = (safety.SafetySupervisor(SafetyConfig(), drive, 0.02) for _ in range(2))
    for k, (theta, cmd, force, fallback) in enumerate(ticks):
        args = dict(
            t_s=0.02 * k, theta_rad=theta, cmd_world=np.array(cmd), status="solved",
            fallback="shifted_plan" if fallback else "", force_body=np.array(force),
        )  # fmt: skip
        rot = rotation_world_to_body(theta)
        a = own.step(safety.SafetyInput(**args))  # type: ignore[arg-type]
        b = given_.step(
            safety.SafetyInput(  # type: ignore[arg-type]
                **args, rot_world_to_body=rot, jacobian_world=drive.jacobian_body @ rot
            )
        )
        assert _same_bits(a.cmd_world, b.cmd_world) and _same_bits(
            a.wheel_cmd_radps, b.wheel_cmd_radps
        )
        assert a.state == b.state
    assert own.events == given_.events


@settings(max_examples=100, deadline=None)
@given(motions=st.lists(st.tuples(vector, vector), min_size=1, max_size=30))
def test_stuck_detector_is_frozen_run_and_excitation(motions):
    """A sensor is judged frozen exactly when its run is a window long and the base's velocity
    or command ranged over the excitation since the run began (an independent account)."""
    from dancempc.config import DetectorsConfig

    cfg = DetectorsConfig(stuck_window_s=0.02)  # 4 samples at 200 Hz
    det = detectors.StuckImuDetector(cfg, 200.0)
    lo, hi = [math.inf] * 6, [-math.inf] * 6
    for k, (vel, cmd) in enumerate(motions):
        det.observe_values(0.0, 0.0, 9.81, 0.0, 0.0, 0.0)  # both sensors frozen from sample 0
        motion = [*vel, *cmd]
        if all(map(math.isfinite, motion)):
            lo, hi = list(map(min, lo, motion)), list(map(max, hi, motion))
        signs = det.tick(np.array(vel), np.array(cmd))
        span = [max(h - l_, 0.0) if h >= l_ else 0.0 for l_, h in zip(lo, hi, strict=True)]
        dv = max(math.hypot(span[0], span[1]), math.hypot(span[3], span[4]))
        excited = (
            dv > cfg.stuck_excitation_mps or max(span[2], span[5]) > cfg.stuck_excitation_radps
        )
        frozen = k + 1 >= det._window and excited
        assert det.stuck == {"accelerometer": frozen, "gyro": frozen}
        assert len(signs) == 2 * frozen


@settings(max_examples=100, deadline=None)
@given(
    x=st.lists(component, min_size=6, max_size=6),
    kind=st.sampled_from(["f8", "view", "2d", "f4", "list"]),
)
def test_record_copy_is_the_float_conversion(x, kind):
    """The record's copies (``controller._float_copy``) are ``np.array(v, dtype=float)``: the
    same bytes, shape and layout, a new array, for float64 arrays (views too) and anything else."""
    from dancempc.controller import _float_copy

    base = np.array(x)
    value = {
        "f8": base, "view": base[::2], "2d": base.reshape(2, 3),
        "f4": base.astype(np.float32), "list": list(x),
    }[kind]  # fmt: skip
    got, expected = _float_copy(value), np.array(value, dtype=float)
    assert got.dtype == expected.dtype and got.shape == expected.shape
    assert got.tobytes() == expected.tobytes() and got.flags.c_contiguous
    assert got is not value and not np.shares_memory(got, base)
