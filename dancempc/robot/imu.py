"""IMU sensor model: true rate and specific force in, a realistic sample (or none) out.

The plant computes the true angular velocity of the ``imu`` frame and the specific force
(classical acceleration minus gravity, expressed in the IMU frame, so +g along z at rest). This
model adds, in this order: bias (constant plus random walk), white noise, range saturation,
quantisation; then it may drop the sample, replace it by NaN, or jitter its timestamp.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dancempc.config import ImuConfig
from dancempc.types import ImuSample

__all__ = ["ImuModel"]

_BLOCK = 256
"""Samples of random numbers drawn per generator call."""


class ImuModel:
    """A 6-axis IMU with noise, bias, saturation, quantisation, dropouts and jitter.

    Parameters
    ----------
    config
        The ``imu`` section of the experiment.
    rng
        The random generator (seeded by the runner) that all sensor randomness draws from.
    """

    def __init__(self, config: ImuConfig, rng: np.random.Generator) -> None:
        self.config = config
        self._rng = rng
        self.dt_s = 1.0 / config.rate_hz
        self._gyro_bias = [float(x) for x in config.gyro_bias_radps]
        self._acc_bias = [float(x) for x in config.acc_bias_mps2]
        self._walk_step = config.gyro_bias_walk_radps_per_sqrt_s * math.sqrt(self.dt_s)
        self._normals: list[list[float]] = []
        self._uniforms: list[list[float]] = []
        self._next = 0
        self._adc_params = (
            config.gyro_noise_radps,
            config.acc_noise_mps2,
            config.gyro_range_radps,
            config.acc_range_mps2,
            config.gyro_lsb_radps,
            config.acc_lsb_mps2,
        )
        self._dropout_probability = config.dropout_probability
        self._nan_probability = config.nan_probability
        self._jitter_s = config.timestamp_jitter_s
        self.extra_gyro_bias_radps = np.zeros(3)
        """An additional bias a fault scenario may set (e.g. a bias step) [rad/s]."""

    def _draw(self) -> tuple[list[float], list[float]]:
        """The next sample's 9 standard normals and 3 uniforms on [0, 1).

        Drawn from the generator in blocks of ``_BLOCK`` samples (one generator call per block
        instead of two per sample); the sequence depends only on the seed.
        """
        if self._next >= len(self._normals):
            self._normals = self._rng.standard_normal((_BLOCK, 9)).tolist()
            self._uniforms = self._rng.random((_BLOCK, 3)).tolist()
            self._next = 0
        i = self._next
        self._next = i + 1
        return self._normals[i], self._uniforms[i]

    @property
    def gyro_bias_radps(self) -> np.ndarray:
        """The current total gyro bias [rad/s]."""
        return np.array(self._gyro_bias) + self.extra_gyro_bias_radps

    def measure(
        self,
        t_s: float,
        gyro_true_radps: np.ndarray | Sequence[float],
        acc_true_mps2: np.ndarray | Sequence[float],
        base_yaw_rate_radps: float = 0.0,
        base_accel_body_mps2: np.ndarray | Sequence[float] | None = None,
    ) -> ImuSample | None:
        """Return the sample the IMU reports at ``t_s`` [s], or None if it is dropped.

        Parameters
        ----------
        t_s
            The nominal sample time [s].
        gyro_true_radps
            True angular velocity of the IMU frame, in that frame (3,) [rad/s].
        acc_true_mps2
            True specific force (classical acceleration minus gravity) in the IMU frame (3,)
            [m/s^2].
        base_yaw_rate_radps, base_accel_body_mps2
            Odometry passed through to the sample (not corrupted).
        """
        # Every call consumes 9 normals and 3 uniforms, so the stream does not depend on which
        # samples are later dropped (both modes of a comparison see the same noise).
        normal, uniform = self._draw()
        u_drop, u_nan, u_jitter = uniform
        bias = self._gyro_bias
        if self._walk_step > 0.0:
            w = self._walk_step
            bias = [bias[0] + w * normal[6], bias[1] + w * normal[7], bias[2] + w * normal[8]]
            self._gyro_bias = bias
        g_sigma, a_sigma, g_range, a_range, g_lsb, a_lsb = self._adc_params
        g0, g1, g2 = (
            gyro_true_radps.tolist() if isinstance(gyro_true_radps, np.ndarray) else gyro_true_radps
        )
        a0, a1, a2 = (
            acc_true_mps2.tolist() if isinstance(acc_true_mps2, np.ndarray) else acc_true_mps2
        )
        e0, e1, e2 = self.extra_gyro_bias_radps.tolist()
        ab = self._acc_bias
        if u_drop < self._dropout_probability:
            return None
        if u_nan < self._nan_probability:
            values = [math.nan] * 6
        else:
            values = [
                _adc(g0 + bias[0] + e0 + g_sigma * normal[0], g_range, g_lsb),
                _adc(g1 + bias[1] + e1 + g_sigma * normal[1], g_range, g_lsb),
                _adc(g2 + bias[2] + e2 + g_sigma * normal[2], g_range, g_lsb),
                _adc(a0 + ab[0] + a_sigma * normal[3], a_range, a_lsb),
                _adc(a1 + ab[1] + a_sigma * normal[4], a_range, a_lsb),
                _adc(a2 + ab[2] + a_sigma * normal[5], a_range, a_lsb),
            ]
        if base_accel_body_mps2 is None:
            values += (0.0, 0.0, 0.0)
        else:
            values += (
                base_accel_body_mps2.tolist()
                if isinstance(base_accel_body_mps2, np.ndarray)
                else base_accel_body_mps2
            )
        # One array for the three vectors (each a separate, non-overlapping view).
        block = np.array(values, dtype=float)
        return ImuSample(
            t_s=float(t_s + self._jitter_s * (2.0 * u_jitter - 1.0)),
            gyro_radps=block[0:3],
            acc_mps2=block[3:6],
            base_yaw_rate_radps=float(base_yaw_rate_radps),
            base_accel_body_mps2=block[6:9],
        )


def _adc(value: float, full_scale: float, lsb: float) -> float:
    """Saturate to +-full_scale, then round to the nearest multiple of lsb (0 = no rounding)."""
    if value > full_scale:
        value = full_scale
    elif value < -full_scale:
        value = -full_scale
    if lsb > 0.0:
        value = round(value / lsb) * lsb
    return value
