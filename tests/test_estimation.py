"""Tests of dancempc.estimation: the paper's per-axis Kalman filter, calibration and dead-band."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import EstimatorConfig, ImuConfig
from dancempc.errors import DanceMpcError
from dancempc.estimation import (
    AttitudeEstimator,
    AxisKalman,
    Calibration,
    EstimateFlag,
    accelerometer_angles,
    deadband,
    steady_state_gain,
)
from dancempc.types import ImuSample

G_MPS2 = 9.80665
DT_S = 0.005  # 200 Hz


def _still_log(
    seconds: float, seed: int, imu: ImuConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An untouched, upright IMU with the sensor model's default white noise and constant bias."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / imu.rate_hz
    n = int(round(seconds / dt))
    t = np.arange(n) * dt
    gyro = np.array(imu.gyro_bias_radps) + imu.gyro_noise_radps * rng.standard_normal((n, 3))
    acc = np.array([0.0, 0.0, G_MPS2]) + imu.acc_noise_mps2 * rng.standard_normal((n, 3))
    return t, gyro, acc


def _random_log(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.cumsum(DT_S * (1.0 + 0.3 * rng.uniform(-1.0, 1.0, n)))
    gyro = 0.3 * rng.standard_normal((n, 3))
    acc = np.array([0.0, 0.0, G_MPS2]) + 1.5 * rng.standard_normal((n, 3))
    yaw = 0.2 * rng.standard_normal(n)
    return t, gyro, acc, yaw


# ------------------------------------------------------------------------------- AxisKalman


def test_bias_estimate_within_5_percent_after_10_s() -> None:
    """On a synthetic rotation with a known gyro bias, the bias estimate is within 5% after 10 s."""
    cfg = EstimatorConfig()
    bias = 0.02  # [rad/s], about 1.1 deg/s
    rng = np.random.default_rng(3)
    n = int(round(10.0 / DT_S))
    t = np.arange(n + 1) * DT_S
    angle = 0.2 * np.sin(2.0 * np.pi * 0.5 * t)
    rate = np.diff(angle) / DT_S  # the mean rate over each interval
    gyro = rate + bias + 0.002 * rng.standard_normal(n)
    measured = angle[1:] + 0.002 * rng.standard_normal(n)
    kf = AxisKalman(DT_S, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle)
    for k in range(n):
        kf.update(gyro[k], measured[k])
    assert abs(kf.bias_radps - bias) <= 0.05 * bias
    assert abs(kf.angle_rad - angle[-1]) < 0.01


def test_steady_state_gain_matches_control_dlqe() -> None:
    """The DARE gain equals python-control's dlqe (current-estimator form) to 1e-6."""
    cfg = EstimatorConfig()
    A = np.array([[1.0, -DT_S], [0.0, 1.0]])
    H = np.array([[1.0, 0.0]])
    Q = np.diag([cfg.q_angle, cfg.q_gyro_bias])
    R = np.array([[cfg.r_angle]])
    L, P_prior, _ = control.dlqe(A, np.eye(2), H, Q, R)
    # dlqe returns the predictor gain L = A P H^T (H P H^T + R)^-1 with P the prior covariance;
    # AxisKalman predicts then corrects, so its gain is K = P H^T (H P H^T + R)^-1 = A^-1 L.
    K_expected = (P_prior @ H.T / (H @ P_prior @ H.T + R)).ravel()
    K = steady_state_gain(DT_S, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle)
    np.testing.assert_allclose(K, K_expected, rtol=0.0, atol=1e-6)
    np.testing.assert_allclose(A @ K, np.asarray(L).ravel(), rtol=0.0, atol=1e-6)
    np.testing.assert_allclose(K, K_expected, rtol=1e-6)


def test_running_filter_converges_to_steady_state_gain() -> None:
    """After many fixed-dt steps the filter's gain equals the DARE gain to 1e-9."""
    cfg = EstimatorConfig()
    kf = AxisKalman(DT_S, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle)
    for _ in range(20000):
        kf.update(0.0, 0.0)
    K = steady_state_gain(DT_S, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle)
    np.testing.assert_allclose(kf.gain, K, rtol=1e-9, atol=1e-12)
    assert kf.healthy
    cov = kf.covariance
    assert cov[0, 1] == cov[1, 0]


def test_predict_follows_equations_1_to_4() -> None:
    """One predict step is X = A X + B u and P = A P A^T + Q (to 1e-15)."""
    p0 = np.array([[2e-3, 3e-5], [3e-5, 4e-5]])
    kf = AxisKalman(DT_S, 1e-6, 1e-8, 1e-3, angle0_rad=0.1, bias0_radps=0.01, p0=p0)
    kf.predict(0.5)
    A = np.array([[1.0, -DT_S], [0.0, 1.0]])
    x = A @ np.array([0.1, 0.01]) + np.array([DT_S, 0.0]) * 0.5
    P = A @ p0 @ A.T + np.diag([1e-6, 1e-8])
    np.testing.assert_allclose([kf.angle_rad, kf.bias_radps], x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(kf.covariance, P, rtol=1e-12, atol=1e-18)
    kf.correct(0.2)
    K = P[:, 0] / (P[0, 0] + 1e-3)
    np.testing.assert_allclose(kf.gain, K, rtol=1e-12)
    np.testing.assert_allclose(
        kf.covariance, (np.eye(2) - np.outer(K, [1.0, 0.0])) @ P, rtol=1e-10, atol=1e-18
    )


def test_axis_kalman_rejects_bad_parameters() -> None:
    """Non-positive noise or a non-SPD p0 raises DanceMpcError."""
    with pytest.raises(DanceMpcError):
        AxisKalman(DT_S, 0.0, 1e-9, 1e-4)
    with pytest.raises(DanceMpcError):
        AxisKalman(DT_S, 1e-7, 1e-9, 1e-4, p0=np.array([[1.0, 2.0], [2.0, 1.0]]))


# ------------------------------------------------------------------------ AttitudeEstimator


def test_axis_conventions_forward_tilt_is_positive_pitch() -> None:
    """A forward tilt (acc_x = -g sin(pitch)) is a positive pitch; roll = atan2(acc_y, acc_z)."""
    pitch = 0.1
    roll, pitch_meas = accelerometer_angles(
        np.array([-G_MPS2 * math.sin(pitch), 0.0, G_MPS2 * math.cos(pitch)])
    )
    assert pitch_meas == pytest.approx(pitch, abs=1e-12)
    assert roll == pytest.approx(0.0, abs=1e-12)
    roll_meas, _ = accelerometer_angles(np.array([0.0, math.sin(0.05), math.cos(0.05)]))
    assert roll_meas == pytest.approx(0.05, abs=1e-12)
    # the estimator starts from the accelerometer and a positive gyro y rate raises pitch
    est = AttitudeEstimator(EstimatorConfig(), DT_S)
    acc = np.array([-G_MPS2 * math.sin(pitch), 0.0, G_MPS2 * math.cos(pitch)])
    out = est.update(ImuSample(0.0, np.zeros(3), acc))
    assert out[1] == pytest.approx(pitch, abs=1e-9)
    before = est.angles_rad[1]
    est.update(ImuSample(DT_S, np.array([0.0, 1.0, 0.0]), acc))
    assert est.angles_rad[1] > before


def test_twist_leak_is_exact_discretisation() -> None:
    """A constant twist rate r gives twist = tau r (1 - exp(-t / tau)) at every sample (1e-12)."""
    cfg = EstimatorConfig(twist_leak_time_constant_s=0.7)
    est = AttitudeEstimator(cfg, DT_S)
    n = 400
    t = np.arange(n) * DT_S
    gyro = np.tile([0.0, 0.0, 0.3], (n, 1))
    acc = np.tile([0.0, 0.0, G_MPS2], (n, 1))
    yaw = np.full(n, 0.1)
    out = est.estimate(t, gyro, acc, yaw)
    t_int = (np.arange(n) + 1) * DT_S  # the first sample integrates over the nominal dt
    expected = 0.7 * 0.2 * (1.0 - np.exp(-t_int / 0.7))
    np.testing.assert_allclose(out[:, 2], expected, rtol=0, atol=1e-12)


def test_streaming_equals_batch() -> None:
    """update() sample by sample and estimate() on the batch agree to 1e-12 (with faults)."""
    t, gyro, acc, yaw = _random_log(3000, seed=7)
    gyro[100] = np.nan
    acc[200, 1] = np.inf
    t[300] = t[299]  # a repeated timestamp
    t[400:] += 0.1  # a gap
    acc[500, 2] = 200.0  # saturated
    cfg = EstimatorConfig()
    batch = AttitudeEstimator(cfg, DT_S)
    out_batch, flags_batch = batch.estimate_flagged(t, gyro, acc, yaw)
    stream = AttitudeEstimator(cfg, DT_S)
    out_stream = np.empty_like(out_batch)
    flags_stream = np.empty(len(t), dtype=int)
    for k in range(len(t)):
        out_stream[k] = stream.update(ImuSample(t[k], gyro[k], acc[k], yaw[k]))
        flags_stream[k] = stream.last_flags
    np.testing.assert_allclose(out_stream, out_batch, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(flags_stream, flags_batch)
    assert np.all(np.isfinite(out_batch))
    assert flags_batch[100] & EstimateFlag.NAN
    assert flags_batch[200] & EstimateFlag.NAN
    assert flags_batch[300] & EstimateFlag.DROPPED
    assert flags_batch[400] & EstimateFlag.DROPPED
    assert flags_batch[500] & EstimateFlag.SATURATED
    assert batch.healthy


def test_reset_restores_initial_state() -> None:
    """reset() makes the estimator reproduce its first run exactly."""
    t, gyro, acc, yaw = _random_log(500, seed=2)
    est = AttitudeEstimator(EstimatorConfig(), DT_S)
    first = est.estimate(t, gyro, acc, yaw)
    est.reset()
    np.testing.assert_array_equal(est.estimate(t, gyro, acc, yaw), first)


def test_nan_sample_predicts_only() -> None:
    """A NaN accelerometer sample integrates the gyro but does not correct."""
    cfg = EstimatorConfig()
    est = AttitudeEstimator(cfg, DT_S)
    est.update(ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, G_MPS2])))
    est.update(ImuSample(DT_S, np.array([0.2, 0.0, 0.0]), np.array([np.nan, 0.0, G_MPS2])))
    assert est.last_flags & EstimateFlag.NAN
    bias = est.roll_filter.bias_radps
    # roll moved by the integrated (bias-corrected) rate only
    assert est.angles_rad[0] == pytest.approx((0.2 - bias) * DT_S, rel=1e-9)


def test_saturated_sample_skips_correction() -> None:
    """A saturated accelerometer sample is flagged and does not pull the angle."""
    est = AttitudeEstimator(EstimatorConfig(), DT_S)
    est.update(ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, G_MPS2])))
    est.update(ImuSample(DT_S, np.zeros(3), np.array([0.0, 200.0, G_MPS2])))
    assert est.last_flags & EstimateFlag.SATURATED
    assert abs(est.angles_rad[0]) < 1e-12


def test_covariance_reset_when_not_spd() -> None:
    """A covariance that loses positive definiteness is reset and flagged."""
    est = AttitudeEstimator(EstimatorConfig(), DT_S)
    est.update(ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, G_MPS2])))
    est.roll_filter._p00 = float("nan")  # simulate numerical breakdown
    assert not est.healthy
    est.update(ImuSample(DT_S, np.zeros(3), np.array([0.0, 0.0, G_MPS2])))
    assert est.last_flags & EstimateFlag.RESET
    assert est.healthy


# ------------------------------------------------------------------- calibration, dead-band


def test_calibration_is_the_mean_of_the_first_n1_samples() -> None:
    """The baseline is the mean of the first N1 triples; later ones are ignored."""
    rng = np.random.default_rng(0)
    angles = rng.standard_normal((50, 3))
    cal = Calibration(20)
    with pytest.raises(DanceMpcError):
        _ = cal.baseline
    done = [cal.add(a) for a in angles]
    assert done.index(True) == 19 and all(done[19:])
    np.testing.assert_allclose(cal.baseline, angles[:20].mean(axis=0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(cal.relative(angles), angles - angles[:20].mean(axis=0), atol=1e-15)


def test_deadband_zero_and_shrink() -> None:
    """Eq. (11): 'zero' keeps values beyond the threshold; 'shrink' moves them toward zero."""
    x = np.array([[0.003, -0.005, 0.006], [-0.004, 0.01, -0.0061]])
    p = np.array([0.004, 0.004, 0.006])
    np.testing.assert_array_equal(
        deadband(x, p), np.array([[0.0, -0.005, 0.0], [0.0, 0.01, -0.0061]])
    )
    np.testing.assert_allclose(
        deadband(x, p, mode="shrink"),
        np.array([[0.0, -0.001, 0.0], [0.0, 0.006, -0.0001]]),
        rtol=0,
        atol=1e-15,
    )
    with pytest.raises(DanceMpcError):
        deadband(x, p, mode="soft")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_still_imu_reads_exactly_zero_after_calibration_and_deadband(seed: int) -> None:
    """An untouched IMU (default noise and bias) reads exactly zero for 60 s with the defaults."""
    cfg = EstimatorConfig()
    imu = ImuConfig()
    t, gyro, acc = _still_log(60.0, seed, imu)
    angles = AttitudeEstimator(cfg, 1.0 / imu.rate_hz).estimate(t, gyro, acc)
    cal = Calibration(cfg.calibration_samples)
    k = 0
    while not cal.add(angles[k]):
        k += 1
    db = cfg.deadband
    rel = deadband(
        cal.relative(angles[k + 1 :]), np.array([db.roll_rad, db.pitch_rad, db.twist_rad]), db.mode
    )
    assert np.all(rel == 0.0)
    # and with margin: the largest relative angle is below half of each threshold
    peak = np.abs(cal.relative(angles[k + 1 :])).max(axis=0)
    assert np.all(peak < 0.5 * np.array([db.roll_rad, db.pitch_rad, db.twist_rad]))


def test_euler_rates_remove_yaw_coupling_at_a_tilt() -> None:
    """Spinning about the vertical while rolled by 0.3 rad: Euler rates hold the tilt (1e-3 rad),
    the paper's direct gyro rates drift away from it."""
    roll = 0.3
    n = 400
    yaw_rate = 1.0  # [rad/s] about the earth vertical
    # body rates of a constant roll with yaw rotation: w = Rx(roll)^T [0, 0, yaw_rate]
    gyro = np.tile([0.0, math.sin(roll) * yaw_rate, math.cos(roll) * yaw_rate], (n, 1))
    acc = np.tile([0.0, G_MPS2 * math.sin(roll), G_MPS2 * math.cos(roll)], (n, 1))
    t = np.arange(n) * DT_S
    coupled = EstimatorConfig(euler_rates=True, r_angle=1.0, q_angle=1e-12)
    direct = EstimatorConfig(euler_rates=False, r_angle=1.0, q_angle=1e-12)
    with_euler = AttitudeEstimator(coupled, DT_S).estimate(t, gyro, acc)
    without = AttitudeEstimator(direct, DT_S).estimate(t, gyro, acc)
    assert np.abs(with_euler[:, :2] - [roll, 0.0]).max() < 1e-3
    assert np.abs(without[:, 1]).max() > 0.1


def test_estimator_runs_exactly_the_axis_filters() -> None:
    """AttitudeEstimator's roll and pitch equal two AxisKalman filters on the same data, bitwise."""
    cfg = EstimatorConfig()
    t, gyro, acc, _ = _random_log(500, seed=9)
    out = AttitudeEstimator(cfg, DT_S).estimate(t, gyro, acc)
    # the estimator's accelerometer angles (math.atan2 may differ from numpy's in the last bit)
    roll_meas = [math.atan2(a[1], a[2]) for a in acc.tolist()]
    pitch_meas = [math.atan2(-a[0], math.hypot(a[1], a[2])) for a in acc.tolist()]
    p0 = np.diag([cfg.r_angle, cfg.initial_bias_std_radps**2])
    filters = [
        AxisKalman(DT_S, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle, roll_meas[0], p0=p0),
        AxisKalman(DT_S, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle, pitch_meas[0], p0=p0),
    ]
    dts = np.diff(t, prepend=0.0)
    dts[0] = DT_S  # the first sample integrates over the nominal period
    for k in range(500):
        for axis, kf in enumerate(filters):
            measured = (roll_meas, pitch_meas)[axis][k]
            assert kf.update(gyro[k, axis], measured, dts[k]) == out[k, axis]


_MIRROR_GYRO = np.array([-1.0, 1.0, -1.0])
"""A reflection y -> -y flips the gyro's x and z (an axial vector)."""
_MIRROR_ACC = np.array([1.0, -1.0, 1.0])
"""... and the specific force's y."""
_MIRROR_BASE = np.array([1.0, -1.0, -1.0])
"""... and the base's (ax, ay, alpha): ay and the yaw acceleration alpha."""


@pytest.mark.parametrize("kind", ["paper", "vqf"])
@pytest.mark.parametrize("batch", [False, True])
@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), alpha=st.floats(0.5, 20.0))
def test_a_mirrored_stream_gives_mirrored_angles_with_self_motion_compensation(
    kind: str, batch: bool, seed: int, alpha: float
) -> None:
    """Self-motion compensation subtracts the base's planar acceleration (ax, ay) only.

    ``base_accel_body_mps2`` is (ax [m/s^2], ay [m/s^2], alpha [rad/s^2]) from every producer
    (both plants, the robot's odometry), so its third entry is a yaw acceleration, not a
    vertical one. Property: the mirror image of a stream (gyro x, z, specific force y, base ay
    and alpha negated) gives roll and twist negated and the same pitch, to 1e-12 rad; and a yaw
    acceleration alone changes no angle. Before, alpha was subtracted from the specific force's
    z (rad/s^2 from m/s^2): a base turning up at 10 rad/s^2 read a level torso's small tilts
    ~2x larger, and a left turn differently from a right one.
    """
    from dancempc.estimate import make_estimator

    rng = np.random.default_rng(seed)
    n, dt = 300, 0.005
    t = np.arange(n) * dt
    gyro = rng.normal(0.0, 0.2, (n, 3))
    acc = rng.normal(0.0, 0.3, (n, 3)) + [0.4, -0.3, 9.8]
    yaw = rng.normal(0.0, 0.5, n)
    base = np.column_stack([rng.normal(0.0, 0.5, (n, 2)), alpha * rng.choice([-1.0, 1.0], n)])
    config = EstimatorConfig(kind=kind, self_motion_compensation=True)  # type: ignore[arg-type]

    def angles(g: np.ndarray, a: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
        est = make_estimator(kind, config, dt)  # type: ignore[arg-type]
        if batch:
            return est.estimate_flagged(t, g, a, w, b)[0]
        return np.array([est.update(ImuSample(t[k], g[k], a[k], w[k], b[k])) for k in range(n)])

    plain = angles(gyro, acc, yaw, base)
    mirror = angles(gyro * _MIRROR_GYRO, acc * _MIRROR_ACC, -yaw, base * _MIRROR_BASE)
    np.testing.assert_allclose(mirror, plain * [-1.0, 1.0, -1.0], rtol=0.0, atol=1e-12)
    planar = base.copy()
    planar[:, 2] = 0.0
    np.testing.assert_allclose(angles(gyro, acc, yaw, planar), plain, rtol=0.0, atol=1e-12)
