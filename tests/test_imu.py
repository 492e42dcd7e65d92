"""The IMU sensor model: each corruption (noise, bias, saturation, ...) on its own."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dancempc.config import ImuConfig
from dancempc.robot.imu import ImuModel

G = 9.80665
CLEAN = {
    "gyro_noise_radps": 0.0,
    "acc_noise_mps2": 0.0,
    "gyro_bias_radps": (0.0, 0.0, 0.0),
    "acc_bias_mps2": (0.0, 0.0, 0.0),
}
GYRO = np.array([0.1, -0.2, 0.3])
ACC = np.array([0.5, -0.4, G])


def _imu(seed=0, **values) -> ImuModel:
    return ImuModel(ImuConfig(**{**CLEAN, **values}), np.random.default_rng(seed))


def _samples(imu, n, gyro=GYRO, acc=ACC):
    dt = 1.0 / imu.config.rate_hz
    return [imu.measure((k + 1) * dt, gyro, acc) for k in range(n)]


def _arrays(samples):
    kept = [s for s in samples if s is not None]
    return (
        np.array([s.t_s for s in kept]),
        np.array([s.gyro_radps for s in kept]),
        np.array([s.acc_mps2 for s in kept]),
    )


def test_clean_imu_reports_the_truth():
    """With every corruption off, the sample is the true rate and specific force, on time."""
    imu = _imu()
    sample = imu.measure(0.123, GYRO, ACC, base_yaw_rate_radps=0.4,
                         base_accel_body_mps2=np.array([0.1, 0.2, 0.3]))  # fmt: skip
    assert sample is not None
    assert sample.t_s == 0.123
    np.testing.assert_array_equal(sample.gyro_radps, GYRO)
    np.testing.assert_array_equal(sample.acc_mps2, ACC)
    assert sample.base_yaw_rate_radps == 0.4
    np.testing.assert_array_equal(sample.base_accel_body_mps2, [0.1, 0.2, 0.3])


def test_white_noise_has_the_configured_std():
    """Noise is zero-mean with the configured per-sample standard deviation (5 % on 4000)."""
    _, gyro, acc = _arrays(_samples(_imu(gyro_noise_radps=0.01, acc_noise_mps2=0.05), 4000))
    np.testing.assert_allclose((gyro - GYRO).std(axis=0), 0.01, rtol=0.05)
    np.testing.assert_allclose((acc - ACC).std(axis=0), 0.05, rtol=0.05)
    np.testing.assert_allclose((gyro - GYRO).mean(axis=0), 0.0, atol=4 * 0.01 / math.sqrt(4000))


def test_constant_bias_is_added():
    _, gyro, acc = _arrays(_samples(_imu(gyro_bias_radps=(0.01, -0.02, 0.03),
                                         acc_bias_mps2=(0.1, 0.0, -0.2)), 10))  # fmt: skip
    np.testing.assert_allclose(gyro, np.tile(GYRO + [0.01, -0.02, 0.03], (10, 1)), atol=1e-15)
    np.testing.assert_allclose(acc, np.tile(ACC + [0.1, 0.0, -0.2], (10, 1)), atol=1e-15)


def test_extra_bias_step_is_added():
    imu = _imu()
    imu.extra_gyro_bias_radps = np.array([0.0, 0.05, 0.0])
    sample = imu.measure(0.0, GYRO, ACC)
    np.testing.assert_allclose(sample.gyro_radps, GYRO + [0.0, 0.05, 0.0])
    np.testing.assert_allclose(imu.gyro_bias_radps, [0.0, 0.05, 0.0])


def test_bias_random_walk_grows_as_sqrt_time():
    """Across seeds, the bias after T seconds has standard deviation walk * sqrt(T) (10 %)."""
    walk, seconds = 0.01, 0.25
    finals = []
    for seed in range(400):
        imu = _imu(seed=seed, gyro_bias_walk_radps_per_sqrt_s=walk)
        _samples(imu, round(seconds * imu.config.rate_hz))
        finals.append(imu.gyro_bias_radps)
    np.testing.assert_allclose(np.std(finals, axis=0), walk * math.sqrt(seconds), rtol=0.1)


def test_saturation_clips_to_the_range():
    """Rates and forces beyond the range read the range (e.g. +-2000 deg/s, +-16 g)."""
    imu = _imu()
    sample = imu.measure(0.0, np.array([100.0, -100.0, 1.0]), np.array([500.0, -500.0, G]))
    rate = math.radians(2000.0)
    np.testing.assert_allclose(sample.gyro_radps, [rate, -rate, 1.0])
    np.testing.assert_allclose(sample.acc_mps2, [16 * G, -16 * G, G])
    small = _imu(gyro_range_radps=0.2, acc_range_mps2=2.0)
    sample = small.measure(0.0, GYRO, ACC)
    np.testing.assert_allclose(sample.gyro_radps, [0.1, -0.2, 0.2])
    np.testing.assert_allclose(sample.acc_mps2, [0.5, -0.4, 2.0])


def test_quantisation_rounds_to_the_lsb():
    lsb_g, lsb_a = math.radians(0.061), 0.0048  # 16-bit at +-2000 deg/s and +-16 g
    imu = _imu(gyro_lsb_radps=lsb_g, acc_lsb_mps2=lsb_a)
    sample = imu.measure(0.0, GYRO, ACC)
    np.testing.assert_allclose(sample.gyro_radps / lsb_g, np.round(sample.gyro_radps / lsb_g),
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(
        sample.acc_mps2 / lsb_a, np.round(sample.acc_mps2 / lsb_a), atol=1e-9
    )
    assert np.max(np.abs(sample.gyro_radps - GYRO)) <= lsb_g / 2 + 1e-15
    assert np.max(np.abs(sample.acc_mps2 - ACC)) <= lsb_a / 2 + 1e-15


def test_dropped_samples_at_the_configured_rate():
    samples = _samples(_imu(dropout_probability=0.2), 5000)
    dropped = sum(s is None for s in samples) / len(samples)
    assert dropped == pytest.approx(0.2, abs=4 * math.sqrt(0.2 * 0.8 / 5000))


def test_nan_samples_at_the_configured_rate():
    _, gyro, acc = _arrays(_samples(_imu(nan_probability=0.1), 5000))
    bad = np.isnan(gyro).all(axis=1)
    assert np.array_equal(bad, np.isnan(acc).all(axis=1))
    assert bad.mean() == pytest.approx(0.1, abs=4 * math.sqrt(0.1 * 0.9 / 5000))
    assert not np.isnan(gyro[~bad]).any()


def test_timestamp_jitter_is_bounded_and_spread():
    imu = _imu(timestamp_jitter_s=0.001)
    t, _, _ = _arrays(_samples(imu, 2000))
    nominal = (np.arange(2000) + 1) / imu.config.rate_hz
    offset = t - nominal
    assert np.max(np.abs(offset)) <= 0.001
    assert np.std(offset) == pytest.approx(0.001 / math.sqrt(3.0), rel=0.1)  # uniform +-jitter


def test_noise_stream_does_not_depend_on_dropouts():
    """The kept samples' noise is the same whether or not other samples are dropped."""
    a = _samples(_imu(seed=5, gyro_noise_radps=0.01), 200)
    b = _samples(_imu(seed=5, gyro_noise_radps=0.01, dropout_probability=0.3), 200)
    for sa, sb in zip(a, b, strict=True):
        if sb is not None:
            np.testing.assert_array_equal(sa.gyro_radps, sb.gyro_radps)
