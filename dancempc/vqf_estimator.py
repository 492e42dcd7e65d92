"""``estimator.kind: vqf``: VQF 6D (the ``vqf`` package) with dancempc's flags and twist channel.

VQF: D. Laidig and T. Seel, "VQF: Highly Accurate IMU Orientation Estimation with Bias Estimation
and Magnetic Disturbance Rejection", Information Fusion 91:187-204, 2023 (PyPI ``vqf``, a C++ core).
Its parameters are ``estimator.vqf`` (VQF's own names, defaults and units), passed unchanged.

What dancempc adds around it (the same for every estimator, see :mod:`dancempc.estimation`):

- sample checks, each flagged (:class:`~dancempc.estimation.EstimateFlag`): a non-finite value
  (``NAN``) or one beyond ``reject_factor`` x the saturation threshold (``REJECTED``, e.g. a
  1e6 rad/s spike or 1e308) is not used: a gyro axis holds its last usable rate, the
  accelerometer is skipped (``VQF.updateGyr`` only); an axis at or beyond saturation
  (``SATURATED``) skips the accelerometer; a repeated or backwards timestamp skips the sample, an
  interval longer than ``max_dt_factor`` periods is not integrated (``VQF.updateAcc`` only), lost
  samples (interval > 1.5 periods) are integrated with the rate held (``DROPPED`` in all three).
- self-motion compensation: the base's known planar body acceleration (ax, ay; not its yaw
  acceleration) is subtracted from the specific force before VQF sees it
  (``estimator.self_motion_compensation``);
- robot-aware rest (``estimator.robot_aware_rest``): VQF's rest bias estimation is switched off
  (``VQF.setRestBiasEstEnabled``) while odometry says the base moves: a steady torso on a moving
  base is not at rest, and VQF would take its slow rotation for gyro bias;
- outputs roll and pitch of VQF's 6D quaternion (Z-Y'-X'' Euler angles) and the twist channel
  (:class:`~dancempc.twist.TwistChannel` on gyro z minus the base's yaw rate minus VQF's z bias,
  re-zeroed at VQF's rests). VQF itself gets the gyro unchanged: subtracting the base's yaw rate
  about the sensor's z axis only (not about the vertical) would feed it a rotation of order yaw
  rate x tilt that is not there.

``GATED`` is never set: VQF 6D weights the accelerometer through its low-pass, it does not gate.

:meth:`VqfEstimator.estimate_flagged` runs the clean stretches of a log through
``VQF.updateBatch`` (compiled loop) and only the flagged samples one by one; it gives the same
result as :meth:`VqfEstimator.update` sample by sample.
"""

from __future__ import annotations

import math

import numpy as np
import vqf

from dancempc.config import EstimatorConfig
from dancempc.errors import DanceMpcError
from dancempc.estimation import (
    EstimateFlag,
    base_still,
    check_rates,
    planar_acceleration,
    run_batch,
)
from dancempc.twist import TwistChannel
from dancempc.types import ImuSample

__all__ = ["VqfEstimator", "euler_from_quaternion"]


def euler_from_quaternion(q_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch, yaw [rad] (intrinsic Z-Y'-X'', ``R = Rz Ry Rx``) of quaternions (..., 4)."""
    q = np.asarray(q_wxyz, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


class VqfEstimator:
    """Roll, pitch (VQF 6D) and twist (gyro z integrated) from IMU samples.

    Parameters
    ----------
    config
        The ``estimator`` section (``config.vqf``: VQF's parameters).
    dt_s
        Nominal IMU sample period [s] (VQF's ``gyrTs``).
    """

    def __init__(self, config: EstimatorConfig, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise DanceMpcError(f"VqfEstimator: dt_s must be finite and > 0, got {dt_s!r}")
        self.config = config
        self.dt_s = float(dt_s)
        self._max_dt_s = config.max_dt_factor * self.dt_s
        self._sat_g = config.saturation_gyro_radps
        self._sat_a = config.saturation_acc_mps2
        self._rej_g = config.reject_factor * config.saturation_gyro_radps
        self._rej_a = config.reject_factor * config.saturation_acc_mps2
        self.reset()

    def reset(self) -> None:
        """Forget all state."""
        cfg = self.config
        self._vqf = vqf.VQF(self.dt_s, **cfg.vqf.vqf_kwargs())
        self._twist = TwistChannel(
            cfg.deadband.twist_rad if cfg.twist_rezero else None, cfg.twist_leak_time_constant_s
        )
        self._t_last: float | None = None
        self._last_rate = [0.0, 0.0, 0.0]
        self._flags = EstimateFlag.NONE
        self._angles = np.zeros(3)
        self._bias = np.zeros(3)
        self._rest_enabled = cfg.vqf.rest_bias_est_enabled
        self._still_mask = np.ones(0, dtype=bool)

    # ---------------------------------------------------------------------------- state
    @property
    def vqf(self) -> vqf.VQF:
        """The underlying ``vqf.VQF`` instance."""
        return self._vqf

    @property
    def angles_rad(self) -> np.ndarray:
        """Current (roll, pitch, twist) [rad]."""
        return self._angles.copy()

    @property
    def bias_radps(self) -> np.ndarray:
        """VQF's gyro bias estimate of x and y [rad/s] (z: :attr:`bias_xyz_radps`)."""
        return self._bias[:2].copy()

    @property
    def bias_xyz_radps(self) -> np.ndarray:
        """VQF's gyro bias estimate (3,) [rad/s]."""
        return self._bias.copy()

    @property
    def last_flags(self) -> EstimateFlag:
        """The flags of the last sample."""
        return self._flags

    @property
    def healthy(self) -> bool:
        """True if the quaternion, bias and twist are finite."""
        return bool(
            np.all(np.isfinite(self._vqf.getQuat6D()))
            and np.all(np.isfinite(self._bias))
            and math.isfinite(self._twist.twist_rad)
        )

    # ---------------------------------------------------------------------------- update
    def update(self, sample: ImuSample) -> np.ndarray:
        """Process one sample; return (roll, pitch, twist) [rad]."""
        acc = np.asarray(sample.acc_mps2, dtype=float)
        if self.config.self_motion_compensation:
            acc = acc - planar_acceleration(sample.base_accel_body_mps2)
        g = np.asarray(sample.gyro_radps, dtype=float)
        still = not self.config.robot_aware_rest or base_still(
            sample.base_yaw_rate_radps, sample.base_accel_body_mps2
        )
        self._flags = self._sample(
            float(sample.t_s), g.tolist(), acc.tolist(), float(sample.base_yaw_rate_radps), still
        )
        return self.angles_rad

    def estimate(
        self,
        t_s: np.ndarray,
        gyro_radps: np.ndarray,
        acc_mps2: np.ndarray,
        base_yaw_rate_radps: np.ndarray | None = None,
    ) -> np.ndarray:
        """Process a batch; return (N, 3) roll, pitch, twist [rad] (as :meth:`update` would)."""
        return self.estimate_flagged(t_s, gyro_radps, acc_mps2, base_yaw_rate_radps)[0]

    def estimate_flagged(
        self,
        t_s: np.ndarray,
        gyro_radps: np.ndarray,
        acc_mps2: np.ndarray,
        base_yaw_rate_radps: np.ndarray | None = None,
        base_accel_body_mps2: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`estimate`, also returning the per-sample flags (N,) as integers."""
        return run_batch(
            self, self._sat_g, self._sat_a,
            t_s, gyro_radps, acc_mps2, base_yaw_rate_radps, base_accel_body_mps2,
        )  # fmt: skip

    # ---------------------------------------------------------------------------- inside
    def _one_by_one(
        self,
        t: np.ndarray,
        gyro: np.ndarray,
        acc: np.ndarray,
        yaw: np.ndarray,
        start: int,
        stop: int,
        out: np.ndarray,
        flags: np.ndarray,
    ) -> None:
        for i in range(start, stop):
            flags[i] = self._sample(
                float(t[i]),
                gyro[i].tolist(),
                acc[i].tolist(),
                float(yaw[i]),
                bool(self._still_mask[i]),
            )
            out[i] = self._angles

    def _run(
        self,
        t: np.ndarray,
        gyro: np.ndarray,
        acc: np.ndarray,
        yaw: np.ndarray,
        start: int,
        stop: int,
        out: np.ndarray,
    ) -> None:
        """Samples start..stop-1, all clean: VQF's compiled batch update."""
        g = np.ascontiguousarray(gyro[start:stop])
        a = np.ascontiguousarray(acc[start:stop])
        self._set_rest_enabled(True)  # clean runs are on a still base
        res = self._vqf.updateBatch(g, a)
        q = res["quat6D"].T  # rows w, x, y, z
        w, x, y, z = q[0], q[1], q[2], q[3]
        out[start:stop, 0] = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        s = 2.0 * (w * y - z * x)
        np.clip(s, -1.0, 1.0, out=s)
        out[start:stop, 1] = np.arcsin(s)
        bias = res["bias"]
        ts = t[start:stop]
        dt = np.empty(stop - start)
        dt[0] = self.dt_s if self._t_last is None else ts[0] - self._t_last
        dt[1:] = np.diff(ts)
        # twist: VQF's z bias and rest (clean runs are on a still base: VQF's rest is valid)
        rate = g[:, 2] - yaw[start:stop] - bias[:, 2]
        twist = self._twist.batch(rate, dt, res["restDetected"])
        out[start:stop, 2] = twist
        self._t_last = float(ts[-1])
        self._last_rate = gyro[stop - 1].tolist()
        self._bias = bias[-1].copy()
        self._angles = out[stop - 1].copy()

    def _set_rest_enabled(self, still: bool) -> None:
        """VQF's rest bias estimation on while the base is still (if the config enables it)."""
        enabled = still and self.config.vqf.rest_bias_est_enabled
        if enabled != self._rest_enabled:
            self._vqf.setRestBiasEstEnabled(enabled)
            self._rest_enabled = enabled

    def _sample(
        self, t: float, g: list[float], a: list[float], yaw_rate: float, still: bool = True
    ) -> EstimateFlag:
        """One sample, with every check (the path of :meth:`update` and of flagged samples).

        ``still``: the robot's base is still (robot-aware rest); else no rest detection.
        """
        flags = EstimateFlag.NONE
        if not math.isfinite(t):
            return EstimateFlag.DROPPED
        dt = self.dt_s if self._t_last is None else t - self._t_last
        if not (math.isfinite(dt) and dt > 0.0):
            return EstimateFlag.DROPPED
        integrate = dt <= self._max_dt_s
        if not integrate or dt > 1.5 * self.dt_s:
            flags |= EstimateFlag.DROPPED
        self._t_last = t
        sat_g, rej_g = self._sat_g, self._rej_g
        rates = list(g)
        flags |= check_rates(rates, self._last_rate, sat_g, rej_g)
        use_acc = True
        if not all(math.isfinite(x) for x in a):
            flags |= EstimateFlag.NAN
            use_acc = False
        elif any(abs(x) > self._rej_a for x in a):
            flags |= EstimateFlag.REJECTED
            use_acc = False
        elif any(abs(x) >= self._sat_a for x in a):
            flags |= EstimateFlag.SATURATED
            use_acc = False
        if flags & EstimateFlag.SATURATED:
            use_acc = False
        if not math.isfinite(yaw_rate) or abs(yaw_rate) > rej_g:
            flags |= EstimateFlag.NAN if not math.isfinite(yaw_rate) else EstimateFlag.REJECTED
            yaw_rate = 0.0
        v = self._vqf
        self._set_rest_enabled(still)
        gyr = np.array(rates)
        if integrate:
            # lost samples: the rate held over the gap (VQF integrates at its fixed period)
            for _ in range(max(1, int(round(dt / self.dt_s)))):
                v.updateGyr(gyr)
        if use_acc:
            v.updateAcc(np.array(a, dtype=float))
        roll, pitch, _ = euler_from_quaternion(v.getQuat6D())
        bias = v.getBiasEstimate()[0]
        rest = bool(v.getRestDetected())  # False while the base moves (robot-aware rest)
        rate = rates[2] - yaw_rate - float(bias[2])
        twist = self._twist.step(rate, dt if integrate else 0.0, rest)
        self._bias = np.asarray(bias, dtype=float)
        self._angles = np.array([float(roll), float(pitch), twist])
        return flags
