"""IMU sensor model: true rate and specific force in, a realistic sample (or none) out.

The plant computes the true angular velocity of the ``imu`` frame and the specific force
(classical acceleration minus gravity, expressed in the IMU frame, so +g along z at rest). This
model adds, in this order: bias (constant plus random walk), white noise, range saturation,
quantisation; then it may drop the sample, replace it by NaN, or jitter its timestamp.
"""

from __future__ import annotations

import math

import numpy as np

from dancempc.config import ImuConfig
from dancempc.types import ImuSample

__all__ = ["ImuModel"]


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
        self._gyro_bias = np.array(config.gyro_bias_radps, dtype=float)
        self._acc_bias = np.array(config.acc_bias_mps2, dtype=float)
        self.extra_gyro_bias_radps = np.zeros(3)
        """An additional bias a fault scenario may set (e.g. a bias step) [rad/s]."""

    @property
    def gyro_bias_radps(self) -> np.ndarray:
        """The current total gyro bias [rad/s]."""
        return self._gyro_bias + self.extra_gyro_bias_radps

    def measure(
        self,
        t_s: float,
        gyro_true_radps: np.ndarray,
        acc_true_mps2: np.ndarray,
        base_yaw_rate_radps: float = 0.0,
        base_accel_body_mps2: np.ndarray | None = None,
    ) -> ImuSample | None:
        """Return the sample the IMU reports at ``t_s`` [s], or None if it is dropped."""
        cfg = self.config
        rng = self._rng
        # Draw every random number each call, so the stream does not depend on which samples
        # are later dropped (both modes of a comparison see the same noise).
        gyro_noise = rng.standard_normal(3)
        acc_noise = rng.standard_normal(3)
        walk = rng.standard_normal(3)
        u_drop, u_nan, jitter = rng.random(), rng.random(), rng.uniform(-1.0, 1.0)
        if cfg.gyro_bias_walk_radps_per_sqrt_s > 0.0:
            self._gyro_bias = (
                self._gyro_bias + cfg.gyro_bias_walk_radps_per_sqrt_s * math.sqrt(self.dt_s) * walk
            )
        gyro = gyro_true_radps + self.gyro_bias_radps + cfg.gyro_noise_radps * gyro_noise
        acc = acc_true_mps2 + self._acc_bias + cfg.acc_noise_mps2 * acc_noise
        gyro = np.clip(gyro, -cfg.gyro_range_radps, cfg.gyro_range_radps)
        acc = np.clip(acc, -cfg.acc_range_mps2, cfg.acc_range_mps2)
        if cfg.gyro_lsb_radps > 0.0:
            gyro = np.round(gyro / cfg.gyro_lsb_radps) * cfg.gyro_lsb_radps
        if cfg.acc_lsb_mps2 > 0.0:
            acc = np.round(acc / cfg.acc_lsb_mps2) * cfg.acc_lsb_mps2
        if u_drop < cfg.dropout_probability:
            return None
        if u_nan < cfg.nan_probability:
            gyro = np.full(3, np.nan)
            acc = np.full(3, np.nan)
        stamp = t_s + cfg.timestamp_jitter_s * jitter
        return ImuSample(
            t_s=float(stamp),
            gyro_radps=gyro,
            acc_mps2=acc,
            base_yaw_rate_radps=float(base_yaw_rate_radps),
            base_accel_body_mps2=(
                np.zeros(3) if base_accel_body_mps2 is None else np.asarray(base_accel_body_mps2)
            ),
        )
