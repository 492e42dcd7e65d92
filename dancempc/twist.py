"""The twist channel: torso twist about z from the gyro, which the accelerometer cannot see.

Why not a leak (issue 11, item 3)
---------------------------------
A torque held for seconds keeps the torsion spring deflected while the torso stands still, so the
gyro reads zero and the twist must simply *stay*. A leak to zero (the old channel, 1 s) makes a
held twist fade and, on release, reads the spring's return as a twist the other way. So the
channel integrates

    d(twist)/dt = gyro_z - bias_z - base_yaw_rate

with ``bias_z`` from calibration (the runner zeroes the gyro on the still pre-roll) and from rest
detection (while the torso is at rest the gyro's low-passed z rate *is* the bias), and the drift
is bounded without a leak:

- the bias error is re-estimated at every rest, so drift grows only at the residual bias rate
  between rests;
- at the onset of each rest, a twist within the dead-band (``estimator.deadband.twist_rad``, the
  jitter the intent layer ignores anyway) is taken as drift and set to zero for that rest; a
  larger one is a held twist and is left alone.

A leak can still be configured (``estimator.twist_leak_time_constant_s``; not the default).

The rest decision and ``bias_z`` come from VQF's own rest detection and bias estimate for
``kind: vqf``, and from :class:`RestDetector` (a first-order version of VQF's rule with VQF's
thresholds, ``estimator.vqf.rest_*``, on the torso's rate relative to the base) for the paper's
filter. For both, rest is only possible while the base is still (robot-aware rest).
:meth:`TwistChannel.step` (one sample) and :meth:`TwistChannel.batch` (vectorised) give the same
result.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["RestDetector", "TwistChannel"]


class TwistChannel:
    """Integrated gyro z minus bias and base yaw rate, re-zeroed at rest within the dead-band.

    Parameters
    ----------
    rezero_threshold_rad
        At the onset of a rest, ``|twist| <=`` this is set to zero for the rest [rad]; None: never.
    leak_time_constant_s
        Optional leak to zero [s] (exact for a rate held over dt); None: no leak (the default).
    """

    def __init__(
        self, rezero_threshold_rad: float | None, leak_time_constant_s: float | None = None
    ) -> None:
        self.rezero_threshold_rad = rezero_threshold_rad
        self.leak_time_constant_s = leak_time_constant_s
        self.reset()

    def reset(self) -> None:
        """Twist zero, not at rest."""
        self.twist_rad = 0.0
        self._prev_rest = False
        self._zeroing = False

    def step(self, rate_radps: float, dt_s: float, rest: bool) -> float:
        """Advance by ``rate_radps`` (gyro z - bias z - base yaw rate) held over ``dt_s``.

        ``dt_s = 0`` integrates nothing (a sample whose interval was not integrated).
        """
        tau = self.leak_time_constant_s
        if tau is None:
            self.twist_rad += rate_radps * dt_s
        elif dt_s > 0.0:
            decay = math.exp(-dt_s / tau)
            self.twist_rad = decay * self.twist_rad + tau * (1.0 - decay) * rate_radps
        m = self.rezero_threshold_rad
        if m is not None and rest:
            if not self._prev_rest:
                self._zeroing = abs(self.twist_rad) <= m
            if self._zeroing:
                self.twist_rad = 0.0
        self._prev_rest = bool(rest)
        return self.twist_rad

    def batch(self, rate_radps: np.ndarray, dt_s: np.ndarray, rest: np.ndarray) -> np.ndarray:
        """:meth:`step` over arrays (N,); returns the twist after each sample [rad]."""
        rate = np.asarray(rate_radps, dtype=float)
        dt = np.asarray(dt_s, dtype=float)
        rest = np.asarray(rest, dtype=bool)
        n = rate.shape[0]
        if n == 0:
            return np.empty(0)
        if self.leak_time_constant_s is not None:
            return np.array(
                [
                    self.step(r, d, s)
                    for r, d, s in zip(rate.tolist(), dt.tolist(), rest.tolist(), strict=True)
                ]
            )
        out = self.twist_rad + np.cumsum(rate * dt)
        m = self.rezero_threshold_rad
        if m is not None and rest.any():
            edges = np.diff(rest.astype(np.int8), prepend=np.int8(self._prev_rest))
            starts = np.flatnonzero(edges == 1).tolist()
            ends = [e for e in (np.flatnonzero(edges == -1) - 1).tolist() if e >= 0]
            if rest[0] and self._prev_rest:
                starts.insert(0, -1)  # a rest carried over from the previous batch
            if rest[-1]:
                ends.append(n - 1)
            total = 0.0  # what the re-zeroings so far subtract from the cumulative sum
            shift = np.zeros(n)
            zeroed: list[tuple[int, int]] = []
            for s, e in zip(starts, ends, strict=True):
                if s == -1:
                    zero = self._zeroing
                    s = 0
                else:
                    zero = abs(out[s] - total) <= m
                    self._zeroing = zero
                if zero:
                    # zero during the rest, then integrate from zero
                    zeroed.append((s, e))
                    if e + 1 < n:
                        shift[e + 1] += out[e] - total
                    total = float(out[e])
            out -= np.cumsum(shift)
            for s, e in zeroed:
                out[s : e + 1] = 0.0
        self.twist_rad = float(out[-1])
        self._prev_rest = bool(rest[-1])
        return out


class RestDetector:
    """Rest from the gyro and accelerometer: a first-order version of VQF's rule.

    Rest when, for ``min_t_s``, the squared deviation of the gyro from its low-pass is below
    ``th_gyr_radps^2``, that low-pass stays within ``bias_clip_radps`` per axis, and the squared
    deviation of the accelerometer from its low-pass is below ``th_acc_mps2^2``. The low-passes
    are first order (time constant ``tau_s``, at the nominal period). At rest, the gyro's
    low-pass is the bias estimate.
    """

    def __init__(
        self,
        dt_s: float,
        tau_s: float,
        min_t_s: float,
        th_gyr_radps: float,
        th_acc_mps2: float,
        bias_clip_radps: float,
    ) -> None:
        self._alpha = 1.0 - math.exp(-dt_s / tau_s)
        self._min_t = min_t_s
        self._th_g2 = th_gyr_radps**2
        self._th_a2 = th_acc_mps2**2
        self._clip = bias_clip_radps
        self.reset()

    @classmethod
    def from_config(cls, vqf: Any, dt_s: float) -> RestDetector:
        """With VQF's rest thresholds (``estimator.vqf``: a :class:`~dancempc.config.VqfConfig`)."""
        deg = math.pi / 180.0
        return cls(
            dt_s,
            vqf.rest_filter_tau_s,
            vqf.rest_min_t_s,
            vqf.rest_th_gyr_degps * deg,
            vqf.rest_th_acc_mps2,
            vqf.bias_clip_degps * deg,
        )

    def reset(self) -> None:
        """No history: the next sample initialises the low-passes."""
        self._gyr_lp: list[float] | None = None
        self._acc_lp = [0.0, 0.0, 0.0]
        self._rest_t = 0.0
        self.rest = False
        self.bias_radps = [0.0, 0.0, 0.0]

    def step(
        self, gyr: list[float], acc: list[float] | None, dt_s: float, base_still: bool = True
    ) -> bool:
        """One sample; return whether at rest.

        ``acc`` None (unusable) or ``base_still`` False (the robot's base moves): not still.
        """
        if self._gyr_lp is None:
            self._gyr_lp = list(gyr)
            if acc is not None:
                self._acc_lp = list(acc)
        glp = self._gyr_lp
        dg = _low_pass_deviation(glp, gyr, self._alpha)
        still = dg < self._th_g2 and max(abs(glp[0]), abs(glp[1]), abs(glp[2])) <= self._clip
        if acc is None or not base_still:
            still = False
        else:
            da = _low_pass_deviation(self._acc_lp, acc, self._alpha)
            still = still and da < self._th_a2
        self._rest_t = self._rest_t + dt_s if still else 0.0
        self.rest = self._rest_t >= self._min_t
        if self.rest:
            self.bias_radps = list(glp)
        return self.rest

    def batch(
        self, gyr: np.ndarray, acc: np.ndarray, dt_s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` over a run of usable samples (N, 3), (N, 3), (N,).

        Returns rest (N,) and the bias estimate after each sample (N, 3) [rad/s].
        """
        import scipy.signal  # here: importing it costs ~0.5 s, and only batches need it

        n = gyr.shape[0]
        if n == 0:
            return np.zeros(0, dtype=bool), np.empty((0, 3))
        if self._gyr_lp is None:
            self._gyr_lp = gyr[0].tolist()
            self._acc_lp = acc[0].tolist()
        al = self._alpha
        b, a = [al], [1.0, al - 1.0]
        g_lp = np.empty((n, 3))
        a_lp = np.empty((n, 3))
        for k in range(3):
            g_lp[:, k] = scipy.signal.lfilter(b, a, gyr[:, k], zi=[(1 - al) * self._gyr_lp[k]])[0]
            a_lp[:, k] = scipy.signal.lfilter(b, a, acc[:, k], zi=[(1 - al) * self._acc_lp[k]])[0]
        dg = np.sum((gyr - g_lp) ** 2, axis=1)
        da = np.sum((acc - a_lp) ** 2, axis=1)
        still = (
            (dg < self._th_g2) & (np.max(np.abs(g_lp), axis=1) <= self._clip) & (da < self._th_a2)
        )
        # time still so far: cumulative dt, restarted wherever not still
        cum = np.cumsum(np.where(still, dt_s, 0.0))
        restart = np.maximum.accumulate(np.where(still, -np.inf, cum))
        rest_t = np.where(np.isneginf(restart), self._rest_t + cum, cum - restart)
        rest = rest_t >= self._min_t
        idx = np.where(rest, np.arange(n), -1)
        np.maximum.accumulate(idx, out=idx)
        bias = np.where((idx >= 0)[:, None], g_lp[np.maximum(idx, 0)], np.asarray(self.bias_radps))
        self._gyr_lp = g_lp[-1].tolist()
        self._acc_lp = a_lp[-1].tolist()
        self._rest_t = float(rest_t[-1])
        self.rest = bool(rest[-1])
        self.bias_radps = bias[-1].tolist()
        return rest, bias


def _low_pass_deviation(lp: list[float], x: list[float], alpha: float) -> float:
    """Low-pass the 3-vector ``x`` into ``lp`` (in place); the squared deviation ``|x - lp|^2``.

    Per axis, unrolled (it runs for every IMU sample): the low-pass, then the squared deviations
    summed in axis order (``0.0 + e0`` is ``e0`` for ``e0 = x**2 >= 0`` or NaN, so this is the
    loop's sum bit for bit).
    """
    x0, x1, x2 = x
    l0 = lp[0] + alpha * (x0 - lp[0])
    l1 = lp[1] + alpha * (x1 - lp[1])
    l2 = lp[2] + alpha * (x2 - lp[2])
    lp[0], lp[1], lp[2] = l0, l1, l2
    return (x0 - l0) ** 2 + (x1 - l1) ** 2 + (x2 - l2) ** 2
