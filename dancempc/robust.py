"""A robust attitude estimator: gravity direction filtered in a gyro-integrated frame.

The paper's idea, gyro integration corrected by the accelerometer's gravity direction with a gyro
bias estimate, without the per-axis Euler approximation, so it is correct at any attitude.
Conventions are those of :mod:`dancempc.estimation` (body x forward, y left, z up; roll about x,
pitch about y, twist about z; Z-Y'-X'' Euler angles).

How it works (after VQF, D. Laidig and T. Seel, Information Fusion 91, 2023)
----------------------------------------------------------------------------
1. Strapdown: the bias-corrected gyro is integrated into a quaternion ``q_g`` (body -> an almost
   inertial frame I that drifts only with the bias error), ``q_g <- q_g (x) exp((w - b) dt / 2)``.
2. The specific force is rotated into I, ``a_I = R(q_g) a``. In I, gravity is almost constant while
   linear acceleration averages out, so ``a_I`` is low-pass filtered by two first-order stages
   (time constant ``robust_tau_acc_s`` each, exact for the sample's dt). The direction of the result
   is gravity in I; rotated back to the body frame it gives roll and pitch, at any attitude.
3. Disturbed accelerometer samples are down-weighted (the first stage's gain is multiplied by a
   weight): by ``1 / (1 + ((|a| - g) / s_a)^2)`` and by ``1 / (1 + (angle / s_i)^2)``, where
   ``angle`` is the innovation, the angle between ``a_I`` and the gravity estimate at the start of
   the current block. A weight below 0.5 sets :attr:`EstimateFlag.GATED`.
4. The gyro bias is estimated per block of ``robust_block_s``: at rest (small spread of gyro and
   accelerometer over the block) from the block's mean rate; in motion with the integral term of a
   Mahony filter, ``b <- b - k_i sum(w (a_b x g_b) dt)`` with ``a_b`` and ``g_b`` the measured and
   estimated gravity directions in the body frame.
5. Twist is the same leaky channel as the paper's estimator, on the bias-corrected gyro z rate minus
   the base's own yaw rate.

Optionally (``config.self_motion_compensation``) the base's known acceleration in the body frame is
subtracted from the specific force before step 2.

Streaming and batch
-------------------
Because the bias, the innovation reference and the rest statistics only change at block
boundaries (counted in samples), a whole block can be processed with vectorised numpy operations
(a prefix-scan quaternion product, closed-form linear recurrences), which is what
:meth:`RobustEstimator.estimate` does; :meth:`RobustEstimator.update` runs the same equations one
sample at a time. They agree to rounding (about 1e-12 rad).

Faults are flagged with :class:`~dancempc.estimation.EstimateFlag` as in the paper's estimator:
non-finite samples are predicted only (the gyro holds its last finite value), intervals ``<= 0``
or longer than ``config.max_dt_factor`` nominal periods are not integrated, saturated samples are
not used to correct, and a non-finite state is reset (``RESET``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from dancempc.config import EstimatorConfig
from dancempc.errors import DanceMpcError
from dancempc.estimation import EstimateFlag, _check_batch
from dancempc.types import ImuSample

__all__ = ["RobustEstimator", "quaternion_from_euler", "quaternion_multiply"]

logger = logging.getLogger(__name__)

_F_DROPPED = int(EstimateFlag.DROPPED)
_F_NAN = int(EstimateFlag.NAN)
_F_SATURATED = int(EstimateFlag.SATURATED)
_F_GATED = int(EstimateFlag.GATED)
_F_RESET = int(EstimateFlag.RESET)


# ------------------------------------------------------------------------ quaternion helpers


def quaternion_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a (x) b`` of quaternions ``(..., 4)`` stored ``[w, x, y, z]``."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quaternion_from_euler(
    roll_rad: np.ndarray, pitch_rad: np.ndarray, yaw_rad: np.ndarray | None = None
) -> np.ndarray:
    """Quaternions ``[w, x, y, z]`` (N, 4) of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (body -> earth)."""
    roll = np.asarray(roll_rad, dtype=float)
    pitch = np.asarray(pitch_rad, dtype=float)
    yaw = np.zeros_like(roll) if yaw_rad is None else np.asarray(yaw_rad, dtype=float)
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


def _scan_complex(z1: np.ndarray, z2: np.ndarray) -> None:
    """In-place prefix products of quaternions held as complex pairs ``q = z1 + z2 j``.

    With ``z1 = w + x i`` and ``z2 = y + z i`` (Cayley-Dickson), the Hamilton product is
    ``(a1 + a2 j)(b1 + b2 j) = (a1 b1 - a2 conj(b2)) + (a1 b2 + a2 conj(b1)) j``: four complex
    multiplications instead of sixteen real ones.
    """
    n = z1.shape[0]
    step = 1
    while step < n:
        a1, a2 = z1[:-step], z2[:-step]
        b1, b2 = z1[step:], z2[step:]
        n1 = a1 * b1 - a2 * np.conj(b2)
        n2 = a1 * b2 + a2 * np.conj(b1)
        z1[step:] = n1
        z2[step:] = n2
        step *= 2


def _rotate_components(
    w: np.ndarray,
    ux: np.ndarray,
    uy: np.ndarray,
    uz: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    vz: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R(q) v`` with the quaternion and the vectors given as component arrays."""
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    return (
        vx + w * tx + (uy * tz - uz * ty),
        vy + w * ty + (uz * tx - ux * tz),
        vz + w * tz + (ux * ty - uy * tx),
    )


def _rotate_scalar(
    w: float, ux: float, uy: float, uz: float, vx: float, vy: float, vz: float
) -> tuple[float, float, float]:
    """``R(q) v`` in plain floats."""
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    return (
        vx + w * tx + (uy * tz - uz * ty),
        vy + w * ty + (uz * tx - ux * tz),
        vz + w * tz + (ux * ty - uy * tx),
    )


def _rotate_inverse_components(
    w: np.ndarray,
    ux: np.ndarray,
    uy: np.ndarray,
    uz: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    vz: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R(q)^T v`` (the conjugate's rotation) with component arrays, without negating ``u``."""
    tx = 2.0 * (uz * vy - uy * vz)
    ty = 2.0 * (ux * vz - uz * vx)
    tz = 2.0 * (uy * vx - ux * vy)
    return (
        vx + w * tx - (uy * tz - uz * ty),
        vy + w * ty - (uz * tx - ux * tz),
        vz + w * tz - (ux * ty - uy * tx),
    )


def _recurrence(c: np.ndarray, d: np.ndarray, y0: np.ndarray) -> np.ndarray:
    """Solve ``y_k = c_k y_{k-1} + d_k`` (k = 0..n-1) from ``y_{-1} = y0``; c (n,), d (m, n).

    Closed form per chunk, ``y_k = C_k (y0 + sum_{j<=k} d_j / C_j)`` with ``C_k = prod c_i``; a new
    chunk starts before ``C`` falls below 1e-8, so the division stays accurate. ``0 < c <= 1``.
    """
    n = c.shape[0]
    out = np.empty((d.shape[0], n))
    if n == 0:
        return out
    cum = np.cumprod(c)
    if cum[-1] >= 1e-8:
        out[:] = cum * (y0[:, None] + np.cumsum(d / cum, axis=1))
        return out
    neg_log = -np.cumsum(np.log(np.maximum(c, 1e-300)))
    start = 0
    y = y0
    while start < n:
        base = neg_log[start - 1] if start else 0.0
        stop = int(np.searchsorted(neg_log, base + 18.0, side="right"))
        stop = min(n, max(stop, start + 1))
        cc = np.cumprod(c[start:stop])
        out[:, start:stop] = cc * (y[:, None] + np.cumsum(d[:, start:stop] / cc, axis=1))
        y = out[:, stop - 1]
        start = stop
    return out


# ------------------------------------------------------------------------------ estimator


@dataclass
class _Batch:
    """A pre-processed batch: component-major (3, n) arrays and per-sample masks."""

    gyro: np.ndarray  # (3, n) [rad/s], non-finite values held
    acc: np.ndarray  # (3, n) [m/s^2], non-finite rows zeroed (and not used)
    yaw: np.ndarray  # (n,) [rad/s]
    half_dt: np.ndarray  # (n,) half the integrated interval [s]
    dt_c: np.ndarray  # (n,) the interval for the filters [s]
    e1: np.ndarray  # (n,) first-order gain of one low-pass stage over dt
    decay: np.ndarray  # (n,) twist leak factor over dt
    correct: np.ndarray  # (n,) bool: the accelerometer may correct
    rest_ok: np.ndarray  # (n,) bool: usable for the rest statistics
    w_norm: np.ndarray  # (n,) weight from the smoothed ||a| - g|
    flags: np.ndarray  # (n,) int flags (written)
    out: np.ndarray  # (n, 3) roll, pitch, twist (written)


class RobustEstimator:
    """Attitude estimator correct at any attitude, with gating and gyro-bias estimation.

    Same interface as :class:`~dancempc.estimation.AttitudeEstimator`: :meth:`update` one sample,
    :meth:`estimate` a batch; both return roll, pitch, twist [rad].

    Parameters
    ----------
    config
        The ``estimator`` section (the ``robust_*`` fields, the fault fields, the twist leak).
    dt_s
        Nominal IMU sample period [s].
    """

    def __init__(self, config: EstimatorConfig, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise DanceMpcError(f"RobustEstimator: dt_s must be finite and > 0, got {dt_s!r}")
        self.config = config
        self.dt_s = float(dt_s)
        self.block_samples = max(1, int(round(config.robust_block_s / self.dt_s)))
        self._max_dt_s = config.max_dt_factor * self.dt_s
        self._cos_gate = math.cos(min(config.robust_gate_innovation_rad, math.pi))
        self.reset()

    # ----------------------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget all state."""
        self._q = np.array([1.0, 0.0, 0.0, 0.0])
        self._bias = np.zeros(3)
        self._y1 = np.array([0.0, 0.0, 1.0])
        self._y2 = np.array([0.0, 0.0, 1.0])
        self._g_ref = np.array([0.0, 0.0, 1.0])
        self._initialised = False
        self._twist = 0.0
        self._dev_lp = 0.0
        self._t_max = -math.inf
        self._last_gyro = np.zeros(3)
        self._count = 0  # samples processed, for the block phase
        self._flags = EstimateFlag.NONE
        self._reset_block()

    def _reset_block(self) -> None:
        self._sum_err = np.zeros(3)
        self._rest_n = 0
        self._rest_sum = np.zeros(12)  # sums of gyro, gyro^2, acc, acc^2

    @property
    def bias_radps(self) -> np.ndarray:
        """Current gyro bias estimate (3,) [rad/s]."""
        return self._bias.copy()

    @property
    def gravity_body(self) -> np.ndarray:
        """Current estimated direction of 'up' in the body frame (unit (3,))."""
        w, x, y, z = (float(v) for v in self._q)
        gx, gy, gz = (float(v) for v in self._y2 / np.linalg.norm(self._y2))
        return np.array(_rotate_scalar(w, -x, -y, -z, gx, gy, gz))

    @property
    def last_flags(self) -> EstimateFlag:
        """The flags of the last sample processed."""
        return self._flags

    @property
    def healthy(self) -> bool:
        """True if the state is finite and the attitude quaternion has unit norm."""
        total = float(self._q.sum() + self._bias.sum() + self._y1.sum() + self._y2.sum())
        if not (math.isfinite(total) and math.isfinite(self._twist)):
            return False
        return abs(float(self._q @ self._q) - 1.0) < 1e-6 and float(self._y2 @ self._y2) > 0.0

    # ---------------------------------------------------------------------- public update
    def update(self, sample: ImuSample) -> np.ndarray:
        """Process one sample; return (roll, pitch, twist) [rad]."""
        g = sample.gyro_radps
        a = sample.acc_mps2
        if self.config.self_motion_compensation:
            a = np.asarray(a, dtype=float) - np.asarray(sample.base_accel_body_mps2, dtype=float)
        return np.array(
            self._step(
                float(sample.t_s),
                float(g[0]),
                float(g[1]),
                float(g[2]),
                float(a[0]),
                float(a[1]),
                float(a[2]),
                float(sample.base_yaw_rate_radps),
            )
        )

    def estimate(
        self,
        t_s: np.ndarray,
        gyro_radps: np.ndarray,
        acc_mps2: np.ndarray,
        base_yaw_rate_radps: np.ndarray | None = None,
        base_accel_body_mps2: np.ndarray | None = None,
    ) -> np.ndarray:
        """Process a batch; return (N, 3) roll, pitch, twist [rad] (same as :meth:`update`).

        Parameters
        ----------
        t_s
            Timestamps (N,) [s].
        gyro_radps
            Angular rates (N, 3) [rad/s].
        acc_mps2
            Specific force (N, 3) [m/s^2].
        base_yaw_rate_radps
            The base's yaw rate (N,) [rad/s]; zeros if None.
        base_accel_body_mps2
            The base's known acceleration (N, 3) [m/s^2], subtracted when
            ``config.self_motion_compensation`` is set.
        """
        return self.estimate_flagged(
            t_s, gyro_radps, acc_mps2, base_yaw_rate_radps, base_accel_body_mps2
        )[0]

    def estimate_flagged(
        self,
        t_s: np.ndarray,
        gyro_radps: np.ndarray,
        acc_mps2: np.ndarray,
        base_yaw_rate_radps: np.ndarray | None = None,
        base_accel_body_mps2: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`estimate`, also returning the per-sample flags (N,) as integers."""
        t, gyro, acc, yaw = _check_batch(t_s, gyro_radps, acc_mps2, base_yaw_rate_radps)
        if base_accel_body_mps2 is not None and self.config.self_motion_compensation:
            acc = acc - np.asarray(base_accel_body_mps2, dtype=float).reshape(acc.shape)
        return self._run(t, gyro, acc, yaw)

    # ------------------------------------------------------------------------- internals
    def _prepare(self, t: np.ndarray, gyro: np.ndarray, acc: np.ndarray, yaw: np.ndarray) -> _Batch:
        """Intervals, faults and state-independent weights of a batch."""
        cfg = self.config
        n = t.shape[0]
        flags = np.zeros(n, dtype=np.int64)
        # ---- intervals: dt from the latest earlier timestamp (a backward or repeated timestamp
        # is skipped and does not move the reference); the first one uses the nominal period
        t_ok = np.isfinite(t)
        t_clean = np.where(t_ok, t, -np.inf)
        prev_max = np.maximum.accumulate(np.concatenate([[self._t_max], t_clean[:-1]]))
        with np.errstate(invalid="ignore"):
            dt = np.where(np.isneginf(prev_max) & t_ok, self.dt_s, t - prev_max)
        skip = ~(t_ok & (dt > 0.0))
        self._t_max = max(self._t_max, float(np.max(t_clean)))
        dt = np.where(skip, 0.0, dt)
        long_gap = dt > self._max_dt_s
        flags[skip | long_gap | (dt > 1.5 * self.dt_s)] |= _F_DROPPED
        dt_int = np.where(long_gap, 0.0, dt)  # integrated interval
        dt_c = np.minimum(dt, self._max_dt_s)  # interval for the filters
        # ---- non-finite values: the gyro holds its last finite value; no correction
        gyro_ok = np.isfinite(gyro)
        if not gyro_ok.all():
            gyro = gyro.copy()
            index = np.arange(n)
            for k in range(3):
                if not gyro_ok[:, k].all():
                    idx = np.maximum.accumulate(np.where(gyro_ok[:, k], index, -1))
                    held = gyro[np.maximum(idx, 0), k]
                    gyro[:, k] = np.where(idx >= 0, held, self._last_gyro[k])
        self._last_gyro = gyro[-1].copy()
        acc_ok = np.isfinite(acc).all(axis=1)
        yaw_ok = np.isfinite(yaw)
        finite = gyro_ok.all(axis=1) & acc_ok
        flags[~(finite & yaw_ok)] |= _F_NAN
        yaw = np.where(yaw_ok, yaw, 0.0)
        acc = np.where(acc_ok[:, None], acc, 0.0)
        saturated = (np.abs(gyro) >= cfg.saturation_gyro_radps).any(axis=1) | (
            np.abs(acc) >= cfg.saturation_acc_mps2
        ).any(axis=1)
        flags[saturated] |= _F_SATURATED
        correct = finite & ~saturated & ~skip
        # ---- adaptive accelerometer weight from the smoothed ||a| - g| (state-independent)
        gyro_t = np.ascontiguousarray(gyro.T)
        acc_t = np.ascontiguousarray(acc.T)
        dev = np.abs(
            np.sqrt(acc_t[0] ** 2 + acc_t[1] ** 2 + acc_t[2] ** 2) - cfg.robust_gravity_mps2
        )
        a_dev = np.where(correct, -np.expm1(-dt_c / cfg.robust_gate_time_constant_s), 0.0)
        dev_lp = _recurrence(1.0 - a_dev, (a_dev * dev)[None, :], np.array([self._dev_lp]))[0]
        self._dev_lp = float(dev_lp[-1])
        ratio = dev_lp / cfg.robust_gate_acc_norm_mps2
        return _Batch(
            gyro=gyro_t,
            acc=acc_t,
            yaw=yaw,
            half_dt=0.5 * dt_int,
            dt_c=dt_c,
            e1=-np.expm1(-dt_c / cfg.robust_tau_acc_s),
            decay=np.exp(-dt_int / cfg.twist_leak_time_constant_s),
            correct=correct,
            rest_ok=correct & (dt > 0.0),
            w_norm=1.0 / (1.0 + ratio * ratio),
            flags=flags,
            out=np.empty((n, 3)),
        )

    def _run(
        self, t: np.ndarray, gyro: np.ndarray, acc: np.ndarray, yaw: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pre-process a batch, then process it block by block."""
        n = t.shape[0]
        if n == 0:
            return np.empty((0, 3)), np.zeros(0, dtype=np.int64)
        b = self._prepare(t, gyro, acc, yaw)
        m = self.block_samples
        # block boundaries (the phase continues from earlier calls)
        first = min(n, m - self._count % m)
        starts = np.concatenate([[0], np.arange(first, n, m)]).astype(np.intp)
        starts = starts[starts < n]
        stops = np.append(starts[1:], n)
        # rest statistics of each block (state-independent): sums of gyro, gyro^2, acc, acc^2
        mask = b.rest_ok.astype(float)
        g, a = b.gyro, b.acc
        stacked = np.concatenate([g, g * g, a, a * a]) * mask
        rest_sums = np.add.reduceat(stacked, starts, axis=1)
        rest_counts = np.add.reduceat(b.rest_ok.astype(np.intp), starts)
        bias_z = np.empty(n)
        resets = []
        twist0 = self._twist
        for i, (start, stop) in enumerate(zip(starts.tolist(), stops.tolist(), strict=True)):
            bias_z[start:stop] = self._bias[2]
            self._rest_sum = self._rest_sum + rest_sums[:, i]
            self._rest_n += int(rest_counts[i])
            self._block_vectorised(b, start, stop)
            self._count += stop - start
            if self._count % m == 0:
                flag = self._end_block()
                if flag:
                    b.flags[stop - 1] |= flag
                    resets.append(stop)
        # twist: leaky integral of the bias-corrected z rate, exact for a rate held over dt
        # (restarting from zero after a reset, as the state does)
        tau = self.config.twist_leak_time_constant_s
        drive = tau * (1.0 - b.decay) * (b.gyro[2] - bias_z - b.yaw)
        edges = [0, *resets, n]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            if hi > lo:
                seg = _recurrence(b.decay[lo:hi], drive[None, lo:hi], np.array([twist0]))[0]
                b.out[lo:hi, 2] = seg
                twist0 = float(seg[-1])
            if hi < n:
                twist0 = 0.0
        self._twist = 0.0 if resets and resets[-1] == n else twist0
        self._flags = EstimateFlag(int(b.flags[-1]))
        return b.out, b.flags

    def _block_vectorised(self, b: _Batch, start: int, stop: int) -> None:
        """Samples ``start:stop`` of one block (constant bias and reference), vectorised."""
        sl = slice(start, stop)
        n = stop - start
        g = b.gyro[:, sl]
        a = b.acc[:, sl]
        cor = b.correct[sl]
        bias = self._bias
        # ---- strapdown: q_k = q_start (x) dq_0 (x) ... (x) dq_k, quaternions as complex pairs
        wx = g[0] - bias[0]
        wy = g[1] - bias[1]
        wz = g[2] - bias[2]
        wn = np.sqrt(wx * wx + wy * wy + wz * wz)
        hdt = b.half_dt[sl]
        half = hdt * wn
        big = half > 1e-12
        sinc = np.where(big, np.sin(half) / np.where(big, wn, 1.0), hdt)
        z1 = np.cos(half) + 1j * (wx * sinc)
        z2 = (wy * sinc) + 1j * (wz * sinc)
        _scan_complex(z1, z2)
        q0 = self._q
        c1 = complex(q0[0], q0[1])
        c2 = complex(q0[2], q0[3])
        zq1 = c1 * z1 - c2 * np.conj(z2)
        zq2 = c1 * z2 + c2 * np.conj(z1)
        qw, qx, qy, qz = zq1.real.copy(), zq1.imag.copy(), zq2.real.copy(), zq2.imag.copy()
        # ---- specific force in I
        x = np.stack(_rotate_components(qw, qx, qy, qz, a[0], a[1], a[2]))
        j = 0  # first sample the low-pass filters run on
        if not self._initialised:
            first = np.flatnonzero(cor)
            if first.size:
                # the filters start at the first usable sample's x, the innovation reference too
                j = int(first[0])
                self._initialised = True
                self._g_ref = x[:, j] / np.linalg.norm(x[:, j])
                self._y1 = x[:, j].copy()
                self._y2 = x[:, j].copy()
            else:
                j = n  # nothing to filter yet: 'up' stays where it is
        # ---- weights: the norm weight, zero where the innovation exceeds the gate
        gr = self._g_ref
        proj = gr @ x
        xnorm2 = np.einsum("ij,ij->j", x, x)
        inside = proj >= self._cos_gate * np.sqrt(xnorm2)
        wgt = np.where(cor & inside, b.w_norm[sl], 0.0)
        gated = cor & (wgt < 0.5)
        if gated.any():
            b.flags[sl][gated] |= _F_GATED
        # ---- two first-order low-pass stages
        e1 = b.e1[sl]
        alpha1 = wgt * e1
        if j == 0:
            y1 = _recurrence(1.0 - alpha1, alpha1 * x, self._y1)
            y2 = _recurrence(1.0 - e1, e1 * y1, self._y2)
        else:
            y1 = np.empty((3, n))
            y2 = np.empty((3, n))
            y1[:, :j] = self._y1[:, None]
            y2[:, :j] = self._y2[:, None]
            y1[:, j:] = _recurrence(1.0 - alpha1[j:], alpha1[j:] * x[:, j:], self._y1)
            y2[:, j:] = _recurrence(1.0 - e1[j:], e1[j:] * y1[:, j:], self._y2)
        # ---- output: gravity direction in the body frame -> roll, pitch
        b2x, b2y, b2z = _rotate_inverse_components(qw, qx, qy, qz, y2[0], y2[1], y2[2])
        out = b.out
        out[sl, 0] = np.arctan2(b2y, b2z)
        out[sl, 1] = np.arctan2(-b2x, np.hypot(b2y, b2z))
        # ---- bias: integral of the drift of the gravity estimate, y2^ x y1^ in the body frame
        b1x, b1y, b1z = _rotate_inverse_components(qw, qx, qy, qz, y1[0], y1[1], y1[2])
        scale = b.dt_c[sl] / np.sqrt(
            (b2x * b2x + b2y * b2y + b2z * b2z) * (b1x * b1x + b1y * b1y + b1z * b1z)
        )
        err = np.stack([b2y * b1z - b2z * b1y, b2z * b1x - b2x * b1z, b2x * b1y - b2y * b1x])
        self._sum_err = self._sum_err + err @ scale
        self._q = np.array([qw[-1], qx[-1], qy[-1], qz[-1]])
        self._y1 = y1[:, -1].copy()
        self._y2 = y2[:, -1].copy()

    def _step(
        self,
        t: float,
        gx: float,
        gy: float,
        gz: float,
        ax: float,
        ay: float,
        az: float,
        yaw: float,
    ) -> tuple[float, float, float]:
        """One sample in plain floats, for the real-time loop.

        The same equations as :meth:`_prepare` and :meth:`_block_vectorised` (tested against them).
        """
        cfg = self.config
        isfinite = math.isfinite
        flags = 0
        # ---- interval
        t_ok = isfinite(t)
        if t_ok:
            dt = self.dt_s if self._t_max == -math.inf else t - self._t_max
            self._t_max = max(self._t_max, t)
        else:
            dt = math.nan
        skip = not (t_ok and dt > 0.0)
        if skip:
            dt = 0.0
        long_gap = dt > self._max_dt_s
        if skip or long_gap or dt > 1.5 * self.dt_s:
            flags |= _F_DROPPED
        dt_int = 0.0 if long_gap else dt
        dt_c = min(dt, self._max_dt_s)
        # ---- faults
        last = self._last_gyro
        gyro_ok = isfinite(gx) and isfinite(gy) and isfinite(gz)
        if not gyro_ok:
            gx = gx if isfinite(gx) else float(last[0])
            gy = gy if isfinite(gy) else float(last[1])
            gz = gz if isfinite(gz) else float(last[2])
        self._last_gyro = np.array([gx, gy, gz])
        acc_ok = isfinite(ax) and isfinite(ay) and isfinite(az)
        finite = gyro_ok and acc_ok
        if not (finite and isfinite(yaw)):
            flags |= _F_NAN
        if not isfinite(yaw):
            yaw = 0.0
        if not acc_ok:
            ax = ay = az = 0.0
        lim_g, lim_a = cfg.saturation_gyro_radps, cfg.saturation_acc_mps2
        if (
            abs(gx) >= lim_g
            or abs(gy) >= lim_g
            or abs(gz) >= lim_g
            or abs(ax) >= lim_a
            or abs(ay) >= lim_a
            or abs(az) >= lim_a
        ):
            flags |= _F_SATURATED
            correct = False
        else:
            correct = finite and not skip
        rest_ok = correct and dt > 0.0
        dev = abs(math.sqrt(ax * ax + ay * ay + az * az) - cfg.robust_gravity_mps2)
        a_dev = -math.expm1(-dt_c / cfg.robust_gate_time_constant_s) if correct else 0.0
        self._dev_lp = (1.0 - a_dev) * self._dev_lp + a_dev * dev
        ratio = self._dev_lp / cfg.robust_gate_acc_norm_mps2
        w_norm = 1.0 / (1.0 + ratio * ratio)
        e1 = -math.expm1(-dt_c / cfg.robust_tau_acc_s)
        decay = math.exp(-dt_int / cfg.twist_leak_time_constant_s)
        # ---- strapdown
        bx, by, bz = (float(v) for v in self._bias)
        wx, wy, wz = gx - bx, gy - by, gz - bz
        wn = math.sqrt(wx * wx + wy * wy + wz * wz)
        hdt = 0.5 * dt_int
        half = hdt * wn
        sinc = math.sin(half) / wn if half > 1e-12 else hdt
        dw, dx, dy, dz = math.cos(half), wx * sinc, wy * sinc, wz * sinc
        pw, px, py, pz = (float(v) for v in self._q)
        qw = pw * dw - px * dx - py * dy - pz * dz
        qx = pw * dx + px * dw + py * dz - pz * dy
        qy = pw * dy - px * dz + py * dw + pz * dx
        qz = pw * dz + px * dy - py * dx + pz * dw
        xx, xy, xz = _rotate_scalar(qw, qx, qy, qz, ax, ay, az)
        y1x, y1y, y1z = (float(v) for v in self._y1)
        y2x, y2y, y2z = (float(v) for v in self._y2)
        if correct:
            if not self._initialised:
                self._initialised = True
                nx = math.sqrt(xx * xx + xy * xy + xz * xz)
                self._g_ref = np.array([xx / nx, xy / nx, xz / nx])
                y1x, y1y, y1z = xx, xy, xz
                y2x, y2y, y2z = xx, xy, xz
            gr = self._g_ref
            proj = float(gr[0]) * xx + float(gr[1]) * xy + float(gr[2]) * xz
            inside = proj >= self._cos_gate * math.sqrt(xx * xx + xy * xy + xz * xz)
            wgt = w_norm if inside else 0.0
            if wgt < 0.5:
                flags |= _F_GATED
            alpha1 = wgt * e1
            c1 = 1.0 - alpha1
            y1x, y1y, y1z = c1 * y1x + alpha1 * xx, c1 * y1y + alpha1 * xy, c1 * y1z + alpha1 * xz
        if self._initialised:
            c2 = 1.0 - e1
            y2x, y2y, y2z = c2 * y2x + e1 * y1x, c2 * y2y + e1 * y1y, c2 * y2z + e1 * y1z
        # ---- outputs
        b2x, b2y, b2z = _rotate_scalar(qw, -qx, -qy, -qz, y2x, y2y, y2z)
        roll = math.atan2(b2y, b2z)
        pitch = math.atan2(-b2x, math.hypot(b2y, b2z))
        tau = cfg.twist_leak_time_constant_s
        self._twist = decay * self._twist + tau * (1.0 - decay) * (gz - bz - yaw)
        # ---- bias error and rest statistics
        b1x, b1y, b1z = _rotate_scalar(qw, -qx, -qy, -qz, y1x, y1y, y1z)
        scale = dt_c / math.sqrt(
            (b2x * b2x + b2y * b2y + b2z * b2z) * (b1x * b1x + b1y * b1y + b1z * b1z)
        )
        self._sum_err = self._sum_err + np.array(
            [
                (b2y * b1z - b2z * b1y) * scale,
                (b2z * b1x - b2x * b1z) * scale,
                (b2x * b1y - b2y * b1x) * scale,
            ]
        )
        if rest_ok:
            self._rest_sum = self._rest_sum + np.array(
                [gx, gy, gz, gx * gx, gy * gy, gz * gz, ax, ay, az, ax * ax, ay * ay, az * az]
            )
            self._rest_n += 1
        self._q = np.array([qw, qx, qy, qz])
        self._y1 = np.array([y1x, y1y, y1z])
        self._y2 = np.array([y2x, y2y, y2z])
        self._count += 1
        if self._count % self.block_samples == 0:
            flags |= self._end_block()
        self._flags = EstimateFlag(flags)
        return roll, pitch, self._twist

    def _end_block(self) -> int:
        """Block boundary: update the bias, renormalise, move the innovation reference."""
        cfg = self.config
        n = self._rest_n
        at_rest = False
        if n >= max(2, int(0.8 * self.block_samples)):
            mean = self._rest_sum / n
            var = np.maximum(
                self._rest_sum[[3, 4, 5, 9, 10, 11]] / n - mean[[0, 1, 2, 6, 7, 8]] ** 2, 0.0
            )
            at_rest = bool(
                var[:3].max() <= cfg.robust_rest_gyro_std_radps**2
                and var[3:].max() <= cfg.robust_rest_acc_std_mps2**2
                and np.abs(mean[:3]).max() <= cfg.robust_rest_gyro_max_radps
            )
            if at_rest:
                self._bias = self._bias + cfg.robust_rest_bias_gain * (mean[:3] - self._bias)
        if not at_rest:
            gain = cfg.robust_bias_gain_per_s / cfg.robust_tau_acc_s
            self._bias = self._bias + gain * self._sum_err
        limit = cfg.robust_bias_max_radps
        self._bias = np.clip(self._bias, -limit, limit)
        self._q = self._q / math.sqrt(float(self._q @ self._q))
        if self._initialised:
            self._g_ref = self._y2 / math.sqrt(float(self._y2 @ self._y2))
        self._reset_block()
        if self.healthy:
            return 0
        logger.warning("robust estimator state not finite: reset")
        count, t_max = self._count, self._t_max
        self.reset()
        self._count, self._t_max = count, t_max
        return _F_RESET
