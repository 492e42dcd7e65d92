"""The paper's attitude estimator: per-axis Kalman filter, calibration and dead-band.

Axis conventions (used everywhere in dancempc)
----------------------------------------------
- Body (IMU) frame: x forward, y left, z up; the accelerometer reads +g along z at rest.
- Roll is the rotation about x, pitch about y, twist about z.
- A push from behind tilts the torso forward: that is a *positive* pitch, and the accelerometer
  then reads ``acc_x = -g sin(pitch)``.
- Angles measured from the accelerometer: ``roll = atan2(acc_y, acc_z)``,
  ``pitch = atan2(-acc_x, hypot(acc_y, acc_z))`` (consistent with intrinsic Z-Y'-X'' Euler angles,
  ``R = Rz(twist) Ry(pitch) Rx(roll)``).
- Angles are radians, rates rad/s, times s, specific force m/s^2.

With ``config.self_motion_compensation`` the base's known planar acceleration in the body frame
(``ax, ay`` of ``ImuSample.base_accel_body_mps2``; its third entry is the yaw acceleration, not
subtracted) is subtracted from the specific force before the accelerometer angles are computed:
without it, a base acceleration of 0.04 m/s^2 already reads as 0.004 rad.

The filter (DESIGN section 3, eqs. 1-7)
---------------------------------------
Per axis the state is ``X = [angle, gyro bias]``, with ``A = [[1, -dt], [0, 1]]``,
``B = [dt, 0]^T``, ``H = [1, 0]``, ``Q = diag(q_angle, q_bias)`` and ``R = r_angle``:

- predict: ``X = A X + B u``, ``P = A P A^T + Q``;
- correct: ``K = P H^T (H P H^T + R)^-1``, ``X = X + K (V - H X)``, ``P = (I - K H) P``.

``Q`` is given per nominal sample; a predict step over a different interval ``dt`` uses
``Q dt / dt_nominal`` (so dropped samples and jitter are handled consistently). Roll and pitch each
run one :class:`AxisKalman` driven by the gyro x / y rate and corrected by the accelerometer angle;
their angles start at the accelerometer angles of the first usable sample. With
``config.euler_rates`` (not the paper; off by default) the filters are driven by the Z-Y'-X''
Euler-angle rates computed from all three gyro axes and the current estimate instead, which
removes the coupling of yaw rate into roll and pitch at larger tilts.

Twist cannot be measured by the accelerometer: :class:`~dancempc.twist.TwistChannel` integrates
``gyro_z - bias_z - base_yaw_rate``, with ``bias_z`` from rest detection
(:class:`~dancempc.twist.RestDetector`, VQF's thresholds ``config.vqf.rest_*``) and a twist within
the dead-band re-zeroed at the onset of a rest (see :mod:`dancempc.twist` for why not a leak).

Faults (issue 7)
----------------
Each sample gets :class:`EstimateFlag` bits:

- ``NAN``: a non-finite gyro or accelerometer value; the sample is predicted only, with the last
  finite rate of that axis, and not corrected.
- ``DROPPED``: the interval since the last integrated sample is ``<= 0`` or more than
  ``config.max_dt_factor`` times the nominal period: the gyro is not integrated over it
  (``dt <= 0`` skips the sample altogether; after a long gap the accelerometer still corrects).
  It is also set when ``dt`` exceeds 1.5 nominal periods (samples were lost); the true ``dt`` is
  then used.
- ``SATURATED``: an axis at or beyond the configured range; the accelerometer correction is
  skipped for that sample.
- ``RESET``: a covariance was not finite symmetric positive definite and was reset to its prior.
- ``GATED``: the accelerometer was rejected by a gate (no estimator gates today; kept for the
  CSV's flag values).
- ``REJECTED``: a value beyond ``config.reject_factor`` x the saturation threshold: it cannot
  come from the sensor (a 1e6 rad/s spike, 1e308), so it is treated like a NaN: the gyro axis
  holds its last usable rate, the accelerometer is not used for that sample.
"""

from __future__ import annotations

import logging
import math
from enum import IntFlag
from typing import Any

import numpy as np
import scipy.linalg

from dancempc.config import EstimatorConfig
from dancempc.errors import DanceMpcError
from dancempc.floats import three_floats
from dancempc.twist import RestDetector, TwistChannel
from dancempc.types import ImuSample

__all__ = [
    "AttitudeEstimator",
    "AxisKalman",
    "Calibration",
    "EstimateFlag",
    "accelerometer_angles",
    "base_still",
    "planar_acceleration",
    "base_still_mask",
    "check_rates",
    "clean_samples",
    "run_batch",
    "runs",
    "deadband",
    "steady_state_gain",
]

logger = logging.getLogger(__name__)


class EstimateFlag(IntFlag):
    """What happened to one IMU sample inside an estimator (bits can combine)."""

    NONE = 0
    DROPPED = 1
    """Samples were lost before this one, or its interval was not integrated (dt <= 0 or long)."""
    NAN = 2
    """A gyro or accelerometer value was NaN or infinite: predicted only."""
    SATURATED = 4
    """An axis was at or beyond its range: no accelerometer correction."""
    GATED = 8
    """The accelerometer was rejected (or down-weighted) as disturbed by linear acceleration."""
    RESET = 16
    """A covariance lost symmetric positive definiteness and was reset."""
    REJECTED = 32
    """A value beyond ``reject_factor`` x the saturation threshold (no sensor reports it, e.g. a
    1e6 rad/s spike or 1e308): not used, like a NaN."""


_NO_FLAGS = EstimateFlag.NONE
"""``EstimateFlag.NONE`` by a global name (an enum member's look-up costs ~1 us per sample)."""


def accelerometer_angles(acc_mps2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch [rad] measured from specific force ``(..., 3)`` [m/s^2].

    ``roll = atan2(acc_y, acc_z)``, ``pitch = atan2(-acc_x, hypot(acc_y, acc_z))``.
    """
    acc = np.asarray(acc_mps2, dtype=float)
    roll = np.arctan2(acc[..., 1], acc[..., 2])
    pitch = np.arctan2(-acc[..., 0], np.hypot(acc[..., 1], acc[..., 2]))
    return roll, pitch


class AxisKalman:
    """Angle + gyro-bias Kalman filter of one attitude axis, eqs. (1)-(7).

    Parameters
    ----------
    dt_s
        Nominal sample period [s]; ``Q`` is per nominal period.
    q_angle
        Process noise of the angle per nominal sample [rad^2].
    q_bias
        Process noise of the gyro bias per nominal sample [(rad/s)^2].
    r_angle
        Variance of the measured (accelerometer) angle [rad^2].
    angle0_rad
        Initial angle [rad].
    bias0_radps
        Initial gyro bias [rad/s].
    p0
        Initial covariance (2, 2); default ``diag(r_angle, 1e-4)``.
    """

    def __init__(
        self,
        dt_s: float,
        q_angle: float,
        q_bias: float,
        r_angle: float,
        angle0_rad: float = 0.0,
        bias0_radps: float = 0.0,
        p0: np.ndarray | None = None,
    ) -> None:
        for name, value in (
            ("dt_s", dt_s),
            ("q_angle", q_angle),
            ("q_bias", q_bias),
            ("r_angle", r_angle),
        ):
            if not (math.isfinite(value) and value > 0.0):
                raise DanceMpcError(f"AxisKalman: {name} must be finite and > 0, got {value!r}")
        self.dt_s = float(dt_s)
        self.q_angle = float(q_angle)
        self.q_bias = float(q_bias)
        self.r_angle = float(r_angle)
        p0 = np.diag([r_angle, 1e-4]) if p0 is None else np.asarray(p0, dtype=float)
        if p0.shape != (2, 2) or not _is_spd(p0[0, 0], 0.5 * (p0[0, 1] + p0[1, 0]), p0[1, 1]):
            raise DanceMpcError(f"AxisKalman: p0 must be a 2x2 SPD matrix, got {p0!r}")
        self._p0 = (float(p0[0, 0]), float(0.5 * (p0[0, 1] + p0[1, 0])), float(p0[1, 1]))
        self._angle = float(angle0_rad)
        self._bias = float(bias0_radps)
        # Covariance stored as its three distinct entries (symmetric by construction).
        self._p00, self._p01, self._p11 = self._p0
        self._k0 = 0.0
        self._k1 = 0.0

    # ------------------------------------------------------------------ state (read-only)
    @property
    def angle_rad(self) -> float:
        """Current angle estimate [rad]."""
        return self._angle

    @property
    def bias_radps(self) -> float:
        """Current gyro bias estimate [rad/s]."""
        return self._bias

    @property
    def covariance(self) -> np.ndarray:
        """A copy of the state covariance (2, 2) [rad^2, rad^2/s; rad^2/s, rad^2/s^2]."""
        return np.array([[self._p00, self._p01], [self._p01, self._p11]])

    @property
    def gain(self) -> np.ndarray:
        """The Kalman gain K (2,) of the last correction."""
        return np.array([self._k0, self._k1])

    @property
    def healthy(self) -> bool:
        """True if the state is finite and the covariance symmetric positive definite."""
        return (
            math.isfinite(self._angle)
            and math.isfinite(self._bias)
            and _is_spd(self._p00, self._p01, self._p11)
        )

    # ------------------------------------------------------------------------- filter
    def predict(self, rate_radps: float, dt_s: float | None = None) -> None:
        """Eqs. (3)-(4): propagate with gyro rate ``rate_radps`` [rad/s] over ``dt_s`` [s]."""
        dt = self.dt_s if dt_s is None else dt_s
        scale = dt / self.dt_s
        self._angle += (rate_radps - self._bias) * dt
        p00, p01, p11 = self._p00, self._p01, self._p11
        # P = A P A^T + Q with A = [[1, -dt], [0, 1]]
        self._p00 = p00 - 2.0 * dt * p01 + dt * dt * p11 + self.q_angle * scale
        self._p01 = p01 - dt * p11
        self._p11 = p11 + self.q_bias * scale

    def correct(self, measured_angle_rad: float) -> None:
        """Eqs. (5)-(7): correct with a measured angle [rad]."""
        p00, p01, p11 = self._p00, self._p01, self._p11
        s = p00 + self.r_angle
        k0 = p00 / s
        k1 = p01 / s
        innovation = measured_angle_rad - self._angle
        self._angle += k0 * innovation
        self._bias += k1 * innovation
        # P = (I - K H) P
        self._p00 = p00 - k0 * p00
        self._p01 = p01 - k0 * p01
        self._p11 = p11 - k1 * p01
        self._k0, self._k1 = k0, k1

    def update(
        self, rate_radps: float, measured_angle_rad: float, dt_s: float | None = None
    ) -> float:
        """Predict with the rate, correct with the measured angle; return the angle [rad]."""
        self.predict(rate_radps, dt_s)
        self.correct(measured_angle_rad)
        return self._angle

    def set_angle(self, angle_rad: float) -> None:
        """Overwrite the angle estimate [rad] (initialisation from a first measurement)."""
        self._angle = float(angle_rad)

    def reset_covariance(self) -> None:
        """Reset the covariance to its initial value (and a non-finite state to zero)."""
        self._p00, self._p01, self._p11 = self._p0
        if not math.isfinite(self._angle):
            self._angle = 0.0
        if not math.isfinite(self._bias):
            self._bias = 0.0


def _is_spd(p00: float, p01: float, p11: float) -> bool:
    return (
        math.isfinite(p00)
        and math.isfinite(p01)
        and math.isfinite(p11)
        and p00 > 0.0
        and p11 > 0.0
        and p00 * p11 - p01 * p01 > 0.0
    )


def steady_state_gain(dt_s: float, q_angle: float, q_bias: float, r_angle: float) -> np.ndarray:
    """Steady-state Kalman gain K (2,) of :class:`AxisKalman` at the nominal period.

    Solves the filter's discrete algebraic Riccati equation for the prior covariance ``P`` with
    :func:`scipy.linalg.solve_discrete_are` and returns ``K = P H^T (H P H^T + R)^-1``, the gain
    that :meth:`AxisKalman.correct` converges to.
    """
    A = np.array([[1.0, -dt_s], [0.0, 1.0]])
    H = np.array([[1.0, 0.0]])
    Q = np.diag([q_angle, q_bias])
    R = np.array([[r_angle]])
    P = scipy.linalg.solve_discrete_are(A.T, H.T, Q, R)
    return (P @ H.T / (H @ P @ H.T + R)).ravel()


class AttitudeEstimator:
    """Roll, pitch (per-axis Kalman) and twist (leaky gyro integral) from IMU samples.

    Parameters
    ----------
    config
        The ``estimator`` section.
    dt_s
        Nominal IMU sample period [s].
    """

    def __init__(self, config: EstimatorConfig, dt_s: float) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise DanceMpcError(f"AttitudeEstimator: dt_s must be finite and > 0, got {dt_s!r}")
        self.config = config
        self.dt_s = float(dt_s)
        self._max_dt_s = config.max_dt_factor * self.dt_s
        self._gyro_limit = config.saturation_gyro_radps
        self._acc_limit = config.saturation_acc_mps2
        self._gyro_reject = config.reject_factor * config.saturation_gyro_radps
        self._acc_reject = config.reject_factor * config.saturation_acc_mps2
        self._euler_rates = config.euler_rates
        self.reset()

    def reset(self) -> None:
        """Forget all state: back to the initial estimate and covariance."""
        cfg = self.config
        p0 = np.diag([cfg.r_angle, cfg.initial_bias_std_radps**2])
        self._roll = AxisKalman(self.dt_s, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle, p0=p0)
        self._pitch = AxisKalman(self.dt_s, cfg.q_angle, cfg.q_gyro_bias, cfg.r_angle, p0=p0)
        self._twist = 0.0
        self._twist_channel = TwistChannel(
            cfg.deadband.twist_rad if cfg.twist_rezero else None, cfg.twist_leak_time_constant_s
        )
        self._rest = RestDetector.from_config(cfg.vqf, self.dt_s)
        self._t_last: float | None = None
        self._initialised = False
        self._last_rate = [0.0, 0.0, 0.0]
        self._flags = EstimateFlag.NONE
        self._count = 0
        self._base_still = True
        self._still_mask = np.ones(0, dtype=bool)

    # ---------------------------------------------------------------------------- state
    @property
    def roll_filter(self) -> AxisKalman:
        """The roll channel's filter."""
        return self._roll

    @property
    def pitch_filter(self) -> AxisKalman:
        """The pitch channel's filter."""
        return self._pitch

    @property
    def angles_rad(self) -> np.ndarray:
        """Current (roll, pitch, twist) [rad]."""
        return np.array([self._roll.angle_rad, self._pitch.angle_rad, self._twist])

    @property
    def bias_radps(self) -> np.ndarray:
        """Current gyro bias estimates of roll and pitch (x, y) [rad/s]."""
        return np.array([self._roll.bias_radps, self._pitch.bias_radps])

    @property
    def last_flags(self) -> EstimateFlag:
        """The flags of the last sample passed to :meth:`update`."""
        return self._flags

    @property
    def healthy(self) -> bool:
        """True if both filters have a finite state and a symmetric positive definite covariance."""
        return self._roll.healthy and self._pitch.healthy and math.isfinite(self._twist)

    # ---------------------------------------------------------------------------- update
    def update(self, sample: ImuSample) -> np.ndarray:
        """Process one sample; return (roll, pitch, twist) [rad]."""
        gx, gy, gz = three_floats(sample.gyro_radps)
        ax, ay, az = three_floats(sample.acc_mps2)
        self.update_values(
            sample.t_s, gx, gy, gz, ax, ay, az,
            sample.base_yaw_rate_radps, sample.base_accel_body_mps2,
        )  # fmt: skip
        return np.array([self._roll._angle, self._pitch._angle, self._twist])

    def update_values(
        self,
        t_s: float,
        gx: float,
        gy: float,
        gz: float,
        ax: float,
        ay: float,
        az: float,
        base_yaw_rate_radps: float,
        base_accel_body_mps2: Any,
    ) -> EstimateFlag:
        """:meth:`update` of one sample given as its numbers; return its flags.

        Gyro ``gx, gy, gz`` [rad/s] and specific force ``ax, ay, az`` [m/s^2] as floats, the
        other arguments as the :class:`~dancempc.types.ImuSample` fields of the same names. The
        controller's per-sample path (no sample or array is made); :attr:`angles_rad` then holds
        the estimate.
        """
        cfg = self.config
        if cfg.self_motion_compensation:  # the base's planar acceleration (not its alpha)
            bx, by, _ = three_floats(base_accel_body_mps2)
            ax, ay = ax - bx, ay - by
        self._base_still = not cfg.robot_aware_rest or base_still(
            base_yaw_rate_radps, base_accel_body_mps2
        )
        flags = self._step(float(t_s), gx, gy, gz, ax, ay, az, float(base_yaw_rate_radps))
        self._flags = flags
        return flags

    def estimate(
        self,
        t_s: np.ndarray,
        gyro_radps: np.ndarray,
        acc_mps2: np.ndarray,
        base_yaw_rate_radps: np.ndarray | None = None,
    ) -> np.ndarray:
        """Process a batch; return (N, 3) roll, pitch, twist [rad], identical to :meth:`update`.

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
        """
        return self.estimate_flagged(t_s, gyro_radps, acc_mps2, base_yaw_rate_radps)[0]

    def estimate_flagged(
        self,
        t_s: np.ndarray,
        gyro_radps: np.ndarray,
        acc_mps2: np.ndarray,
        base_yaw_rate_radps: np.ndarray | None = None,
        base_accel_body_mps2: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`estimate`, also returning the per-sample flags (N,) as integers.

        ``base_accel_body_mps2`` (N, 3): its planar part (ax, ay) [m/s^2] is subtracted from the
        specific force when ``config.self_motion_compensation`` is set (as :meth:`update` does
        with the sample's); the third entry, alpha [rad/s^2], is not.
        """
        return run_batch(
            self, self._gyro_limit, self._acc_limit,
            t_s, gyro_radps, acc_mps2, base_yaw_rate_radps, base_accel_body_mps2,
        )  # fmt: skip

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
        """Samples start..stop-1 through :meth:`_step` (those that need a check)."""
        roll, pitch = self._roll, self._pitch
        for i in range(start, stop):
            gx, gy, gz = gyro[i].tolist()
            ax, ay, az = acc[i].tolist()
            self._base_still = bool(self._still_mask[i])
            flags[i] = self._step(float(t[i]), gx, gy, gz, ax, ay, az, float(yaw[i]))
            out[i, 0] = roll._angle
            out[i, 1] = pitch._angle
            out[i, 2] = self._twist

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
        """Samples start..stop-1, all clean (nothing to flag): :meth:`_step`'s equations.

        The checks are done in advance; the accelerometer angles and the twist channel are
        vectorised.
        """
        ts = t[start:stop]
        g = gyro[start:stop]
        a = acc[start:stop]
        m = stop - start
        dt = np.empty(m)
        dt[0] = self.dt_s if self._t_last is None else ts[0] - self._t_last
        dt[1:] = np.diff(ts)
        roll_meas, pitch_meas = accelerometer_angles(a)
        roll, pitch = self._roll, self._pitch
        if not self._initialised:
            roll.set_angle(float(roll_meas[0]))
            pitch.set_angle(float(pitch_meas[0]))
            self._initialised = True
        shared = roll._p00 == pitch._p00 and roll._p01 == pitch._p01 and roll._p11 == pitch._p11
        if not shared:
            self._run_general(g, dt, roll_meas, pitch_meas, out[start:stop])
        else:
            self._run_shared(g, dt, roll_meas, pitch_meas, out[start:stop])
        # rest and bias from the torso's rotation relative to the base (base yaw rate removed)
        rel = g.copy()
        rel[:, 2] -= yaw[start:stop]
        rest, bias = self._rest.batch(rel, a, dt)
        self._twist_channel_batch(rel[:, 2] - bias[:, 2], dt, rest, out, start)
        self._t_last = float(ts[-1])
        self._last_rate = g[-1].tolist()
        self._count += m

    def _twist_channel_batch(
        self, rate: np.ndarray, dt: np.ndarray, rest: np.ndarray, out: np.ndarray, start: int
    ) -> None:
        twist = self._twist_channel.batch(rate, dt, rest)
        out[start : start + twist.shape[0], 2] = twist
        self._twist = float(twist[-1])

    def _run_shared(
        self,
        g: np.ndarray,
        dt: np.ndarray,
        roll_meas: np.ndarray,
        pitch_meas: np.ndarray,
        out: np.ndarray,
    ) -> None:
        """Both axes share covariance and gain (the usual case): one covariance update."""
        roll, pitch = self._roll, self._pitch
        dt_nom = self.dt_s
        qa, qb, r_angle = roll.q_angle, roll.q_bias, roll.r_angle
        p00, p01, p11 = roll._p00, roll._p01, roll._p11
        ra, rb, pa, pb = roll._angle, roll._bias, pitch._angle, pitch._bias
        k0 = k1 = 0.0
        euler = self._euler_rates
        sin, cos, tan = math.sin, math.cos, math.tan
        res = np.empty((g.shape[0], 2))
        for i, (d, gx, gy, gz, mr, mp) in enumerate(
            zip(
                dt.tolist(),
                g[:, 0].tolist(),
                g[:, 1].tolist(),
                g[:, 2].tolist(),
                roll_meas.tolist(),
                pitch_meas.tolist(),
                strict=True,
            )
        ):
            if euler:
                # Euler-angle kinematics of Z-Y'-X'' (as in _step)
                s_phi, c_phi = sin(ra), cos(ra)
                gx, gy = gx + (gy * s_phi + gz * c_phi) * tan(pa), gy * c_phi - gz * s_phi
            scale = d / dt_nom
            ra += (gx - rb) * d
            pa += (gy - pb) * d
            p00, p01, p11 = (
                p00 - 2.0 * d * p01 + d * d * p11 + qa * scale,
                p01 - d * p11,
                p11 + qb * scale,
            )
            s = p00 + r_angle
            k0 = p00 / s
            k1 = p01 / s
            inn = mr - ra
            ra += k0 * inn
            rb += k1 * inn
            inn = mp - pa
            pa += k0 * inn
            pb += k1 * inn
            p00, p01, p11 = p00 - k0 * p00, p01 - k0 * p01, p11 - k1 * p01
            if not (p00 > 0.0 and p11 > 0.0 and p00 * p11 - p01 * p01 > 0.0):
                # not SPD (never seen in practice): the careful path resets and flags it
                roll._p00 = pitch._p00 = p00
                roll._p01 = pitch._p01 = p01
                roll._p11 = pitch._p11 = p11
                roll.reset_covariance()
                pitch.reset_covariance()
                logger.warning("estimator covariance not SPD, reset")
                p00, p01, p11 = roll._p00, roll._p01, roll._p11
            res[i, 0] = ra
            res[i, 1] = pa
        out[:, :2] = res
        roll._angle, roll._bias, pitch._angle, pitch._bias = ra, rb, pa, pb
        roll._p00 = pitch._p00 = p00
        roll._p01 = pitch._p01 = p01
        roll._p11 = pitch._p11 = p11
        roll._k0 = pitch._k0 = k0
        roll._k1 = pitch._k1 = k1

    def _run_general(
        self,
        g: np.ndarray,
        dt: np.ndarray,
        roll_meas: np.ndarray,
        pitch_meas: np.ndarray,
        out: np.ndarray,
    ) -> None:
        """Euler-angle rates or distinct covariances: the axis filters' own methods."""
        roll, pitch = self._roll, self._pitch
        euler = self._euler_rates
        for i, (d, gg, mr, mp) in enumerate(
            zip(dt.tolist(), g.tolist(), roll_meas.tolist(), pitch_meas.tolist(), strict=True)
        ):
            if euler:
                phi, theta = roll._angle, pitch._angle
                s_phi, c_phi = math.sin(phi), math.cos(phi)
                u_roll = gg[0] + (gg[1] * s_phi + gg[2] * c_phi) * math.tan(theta)
                u_pitch = gg[1] * c_phi - gg[2] * s_phi
            else:
                u_roll, u_pitch = gg[0], gg[1]
            roll.predict(u_roll, d)
            pitch.predict(u_pitch, d)
            roll.correct(mr)
            pitch.correct(mp)
            if not (roll.healthy and pitch.healthy):
                roll.reset_covariance()
                pitch.reset_covariance()
                logger.warning("estimator covariance not SPD, reset")
            out[i, 0] = roll._angle
            out[i, 1] = pitch._angle

    def _step(
        self,
        t: float,
        gx: float,
        gy: float,
        gz: float,
        ax: float,
        ay: float,
        az: float,
        yaw_rate: float,
    ) -> EstimateFlag:
        """One sample of the estimator, shared by :meth:`update` and :meth:`estimate`."""
        flags = _NO_FLAGS
        self._count += 1
        # ---- interval
        if not math.isfinite(t):
            logger.debug("sample %d: timestamp %r not finite, skipped", self._count, t)
            return EstimateFlag.DROPPED
        if self._t_last is None:
            dt = self.dt_s
        else:
            dt = t - self._t_last
        if not math.isfinite(dt) or dt <= 0.0:
            # a repeated, backwards or unreadable timestamp: nothing can be integrated
            logger.debug("sample %d: dt %r <= 0 or not finite, skipped", self._count, dt)
            return EstimateFlag.DROPPED
        integrate = True
        if dt > self._max_dt_s:
            integrate = False
            flags |= EstimateFlag.DROPPED
            logger.debug(
                "sample %d: dt %.6g s > %.6g s, not integrated", self._count, dt, self._max_dt_s
            )
        elif dt > 1.5 * self.dt_s:
            flags |= EstimateFlag.DROPPED
        self._t_last = t
        # ---- non-finite or impossible values: predict with the last usable rate, no correction
        rates = [gx, gy, gz]
        lim_g, lim_a = self._gyro_limit, self._acc_limit
        rej_g, rej_a = self._gyro_reject, self._acc_reject
        correct = True
        if (
            abs(gx) < lim_g
            and abs(gy) < lim_g
            and abs(gz) < lim_g
            and abs(ax) < lim_a
            and abs(ay) < lim_a
            and abs(az) < lim_a
            and abs(yaw_rate) < rej_g
        ):  # finite and in range (the usual case; NaN compares False)
            self._last_rate = rates
        else:
            flags |= check_rates(rates, self._last_rate, lim_g, rej_g)
            if not (math.isfinite(ax) and math.isfinite(ay) and math.isfinite(az)):
                flags |= EstimateFlag.NAN
            elif abs(ax) > rej_a or abs(ay) > rej_a or abs(az) > rej_a:
                flags |= EstimateFlag.REJECTED
            elif abs(ax) >= lim_a or abs(ay) >= lim_a or abs(az) >= lim_a:
                flags |= EstimateFlag.SATURATED
            if flags & (EstimateFlag.NAN | EstimateFlag.REJECTED | EstimateFlag.SATURATED):
                correct = False
            if not math.isfinite(yaw_rate):
                yaw_rate = 0.0
                flags |= EstimateFlag.NAN
            elif abs(yaw_rate) > rej_g:
                yaw_rate = 0.0
                flags |= EstimateFlag.REJECTED
        # ---- first usable sample: start from the accelerometer's angles
        roll_meas = pitch_meas = 0.0
        if correct:
            roll_meas = math.atan2(ay, az)
            pitch_meas = math.atan2(-ax, math.hypot(ay, az))
            if not self._initialised:
                self._roll.set_angle(roll_meas)
                self._pitch.set_angle(pitch_meas)
                self._initialised = True
        # ---- roll, pitch: eqs. (1)-(7)
        roll, pitch = self._roll, self._pitch
        if integrate:
            if self._euler_rates:
                # Euler-angle kinematics of Z-Y'-X'': the rates of roll and pitch, not of the axes
                phi, theta = roll._angle, pitch._angle
                s_phi, c_phi = math.sin(phi), math.cos(phi)
                wy_wz = rates[1] * s_phi + rates[2] * c_phi
                u_roll = rates[0] + wy_wz * math.tan(theta)
                u_pitch = rates[1] * c_phi - rates[2] * s_phi
            else:
                u_roll, u_pitch = rates[0], rates[1]
        shared = roll._p00 == pitch._p00 and roll._p01 == pitch._p01 and roll._p11 == pitch._p11
        if shared:
            # Both axes have the same Q, R, dt and corrections, hence the same covariance and
            # gain: AxisKalman.predict/correct inlined, with the covariance computed once.
            p00, p01, p11 = roll._p00, roll._p01, roll._p11
            if integrate:
                scale = dt / self.dt_s
                roll._angle += (u_roll - roll._bias) * dt
                pitch._angle += (u_pitch - pitch._bias) * dt
                p00, p01, p11 = (
                    p00 - 2.0 * dt * p01 + dt * dt * p11 + roll.q_angle * scale,
                    p01 - dt * p11,
                    p11 + roll.q_bias * scale,
                )
            if correct:
                s = p00 + roll.r_angle
                k0 = p00 / s
                k1 = p01 / s
                innovation = roll_meas - roll._angle
                roll._angle += k0 * innovation
                roll._bias += k1 * innovation
                innovation = pitch_meas - pitch._angle
                pitch._angle += k0 * innovation
                pitch._bias += k1 * innovation
                p00, p01, p11 = p00 - k0 * p00, p01 - k0 * p01, p11 - k1 * p01
                roll._k0 = pitch._k0 = k0
                roll._k1 = pitch._k1 = k1
            roll._p00 = pitch._p00 = p00
            roll._p01 = pitch._p01 = p01
            roll._p11 = pitch._p11 = p11
        else:
            if integrate:
                roll.predict(u_roll, dt)
                pitch.predict(u_pitch, dt)
            if correct:
                roll.correct(roll_meas)
                pitch.correct(pitch_meas)
        if not (
            _is_spd(roll._p00, roll._p01, roll._p11)
            and (shared or _is_spd(pitch._p00, pitch._p01, pitch._p11))
        ):
            roll.reset_covariance()
            pitch.reset_covariance()
            flags |= EstimateFlag.RESET
            logger.warning("sample %d: estimator covariance not SPD, reset", self._count)
        # ---- twist: gyro z - rest bias - base yaw rate, integrated (see dancempc.twist)
        rel = [rates[0], rates[1], rates[2] - yaw_rate]  # relative to the base's heading
        rest = self._rest.step(rel, [ax, ay, az] if correct else None, dt, self._base_still)
        self._twist = self._twist_channel.step(
            rel[2] - self._rest.bias_radps[2], dt if integrate else 0.0, rest
        )
        return flags


def check_rates(
    rates: list[float], last_rate: list[float], saturation: float, reject: float
) -> EstimateFlag:
    """The gyro check both estimators share, per axis, in place.

    A non-finite rate (NAN) or one beyond ``reject`` (REJECTED) is replaced by ``last_rate``'s;
    one at or beyond ``saturation`` is kept and flagged SATURATED; every usable rate becomes the
    axis's ``last_rate``. Returns the flags.
    """
    flags = EstimateFlag.NONE
    for k in range(3):
        r = rates[k]
        if not math.isfinite(r):
            flags |= EstimateFlag.NAN
            rates[k] = last_rate[k]
        elif abs(r) > reject:
            flags |= EstimateFlag.REJECTED
            rates[k] = last_rate[k]
        else:
            if abs(r) >= saturation:
                flags |= EstimateFlag.SATURATED
            last_rate[k] = r
    return flags


def run_batch(
    estimator: Any,
    gyro_limit: float,
    acc_limit: float,
    t_s: np.ndarray,
    gyro_radps: np.ndarray,
    acc_mps2: np.ndarray,
    base_yaw_rate_radps: np.ndarray | None,
    base_accel_body_mps2: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray]:
    """The batch driver both estimators share: ``(angles (N, 3) [rad], flags (N,))``.

    Runs of clean samples on a still base (:func:`clean_samples`, :func:`base_still_mask`) go
    to ``estimator._run`` (a vectorised or compiled update), every other sample to
    ``estimator._one_by_one`` (the per-sample checks), so the result is the per-sample
    ``update``'s. ``gyro_limit``/``acc_limit`` are the estimator's saturation levels.
    """
    t, gyro, acc, yaw = _check_batch(t_s, gyro_radps, acc_mps2, base_yaw_rate_radps)
    n = t.shape[0]
    still = base_still_mask(yaw, base_accel_body_mps2, n)
    if not estimator.config.robot_aware_rest:
        still[:] = True
    if base_accel_body_mps2 is not None and estimator.config.self_motion_compensation:
        acc = acc - planar_acceleration(base_accel_body_mps2).reshape(acc.shape)
    out = np.empty((n, 3))
    flags = np.zeros(n, dtype=np.int64)
    if n == 0:
        return out, flags
    clean = clean_samples(
        t, gyro, acc, yaw, estimator._t_last, estimator.dt_s, gyro_limit, acc_limit
    )
    clean &= still  # samples on a moving base: the one-by-one path (no rest there)
    estimator._still_mask = still
    k = 0
    for start, stop in runs(clean):
        estimator._one_by_one(t, gyro, acc, yaw, k, start, out, flags)
        estimator._run(t, gyro, acc, yaw, start, stop, out)
        k = stop
    estimator._one_by_one(t, gyro, acc, yaw, k, n, out, flags)
    estimator._flags = EstimateFlag(int(flags[-1]))
    return out, flags


def clean_samples(
    t: np.ndarray,
    gyro: np.ndarray,
    acc: np.ndarray,
    yaw: np.ndarray,
    t_last: float | None,
    dt_s: float,
    saturation_gyro: float,
    saturation_acc: float,
) -> np.ndarray:
    """Which samples need no check (nothing to flag), vectorised.

    Finite and below saturation, interval in (0, 1.5 dt_s] after an accepted timestamp
    (``t_last``: the last one before the batch).
    """
    prev = np.empty_like(t)
    prev[0] = (t[0] - dt_s) if t_last is None else t_last
    prev[1:] = t[:-1]
    with np.errstate(invalid="ignore"):
        dt = t - prev
        clean = (dt > 0.0) & (dt <= 1.5 * dt_s) & (np.abs(yaw) < saturation_gyro)
        for k in range(3):  # column by column: much faster than a reduction over axis 1
            clean &= np.abs(gyro[:, k]) < saturation_gyro  # NaN compares False
            clean &= np.abs(acc[:, k]) < saturation_acc
    # after a skipped sample (dt <= 0 or NaN time) the interval is measured from the last
    # accepted timestamp: leave those to the careful path
    clean[1:] &= np.isfinite(t[:-1]) & (t[1:] > t[:-1])
    return clean


BASE_STILL_EPS = 1e-6
"""|base acceleration| [m/s^2] and |base yaw rate| [rad/s] below which the base is still."""


def planar_acceleration(base_accel_body_mps2: Any) -> np.ndarray:
    """The specific force a base acceleration ``(ax, ay, alpha)`` adds: ``(ax, ay, 0)`` [m/s^2].

    For self-motion compensation. The third entry of ``ImuSample.base_accel_body_mps2`` is the
    yaw acceleration alpha [rad/s^2] (a wheeled base does not accelerate vertically), so it is
    never subtracted from the specific force's z.
    """
    out = np.array(base_accel_body_mps2, dtype=float)
    out[..., 2] = 0.0
    return out


def base_still_mask(yaw: np.ndarray, base_accel_body_mps2: np.ndarray | None, n: int) -> np.ndarray:
    """Samples (N,) at which the robot's base is still (odometry), for robot-aware rest."""
    with np.errstate(invalid="ignore"):
        still = ~(np.abs(yaw) > BASE_STILL_EPS)
        if base_accel_body_mps2 is not None:
            acc = np.asarray(base_accel_body_mps2, dtype=float).reshape(n, 3)
            still &= ~np.any(np.abs(acc) > BASE_STILL_EPS, axis=1)
    return still


def base_still(yaw_rate: float, base_accel_body_mps2: np.ndarray) -> bool:
    """One sample's :func:`base_still_mask`."""
    a = base_accel_body_mps2
    return not (
        abs(yaw_rate) > BASE_STILL_EPS
        or abs(a[0]) > BASE_STILL_EPS
        or abs(a[1]) > BASE_STILL_EPS
        or abs(a[2]) > BASE_STILL_EPS
    )


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The (start, stop) index pairs of the runs of True in a boolean array."""
    edges = np.flatnonzero(np.diff(mask.astype(np.int8), prepend=np.int8(0), append=np.int8(0)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def _check_batch(
    t_s: np.ndarray,
    gyro_radps: np.ndarray,
    acc_mps2: np.ndarray,
    base_yaw_rate_radps: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate and convert batch inputs to float arrays of shapes (N,), (N,3), (N,3), (N,)."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    gyro = np.asarray(gyro_radps, dtype=float)
    acc = np.asarray(acc_mps2, dtype=float)
    n = t.shape[0]
    if gyro.shape != (n, 3) or acc.shape != (n, 3):
        raise DanceMpcError(
            f"estimate: expected t_s (N,), gyro (N, 3), acc (N, 3); got {t.shape}, "
            f"{gyro.shape}, {acc.shape}"
        )
    if base_yaw_rate_radps is None:
        yaw = np.zeros(n)
    else:
        yaw = np.asarray(base_yaw_rate_radps, dtype=float).reshape(-1)
        if yaw.shape != (n,):
            raise DanceMpcError(f"estimate: base_yaw_rate_radps must be ({n},), got {yaw.shape}")
    return t, gyro, acc, yaw


class Calibration:
    """Eq. (10): the baseline is the mean of the first ``n_samples`` angle triples at rest.

    Parameters
    ----------
    n_samples
        N1, the number of still samples averaged.
    """

    def __init__(self, n_samples: int) -> None:
        if int(n_samples) < 1:
            raise DanceMpcError(f"Calibration: n_samples must be >= 1, got {n_samples!r}")
        self.n_samples = int(n_samples)
        self._sum = np.zeros(3)
        self._count = 0
        self._baseline: np.ndarray | None = None

    def add(self, angles: np.ndarray) -> bool:
        """Add one (roll, pitch, twist) triple [rad] (ignored once done); return :attr:`done`.

        Non-finite triples are not counted.
        """
        if self._baseline is not None:
            return True
        angles = np.asarray(angles, dtype=float).reshape(3)
        if not np.all(np.isfinite(angles)):
            logger.debug("calibration: non-finite angles ignored")
            return False
        self._sum += angles
        self._count += 1
        if self._count >= self.n_samples:
            self._baseline = self._sum / self._count
        return self._baseline is not None

    @property
    def done(self) -> bool:
        """True once ``n_samples`` triples have been averaged."""
        return self._baseline is not None

    @property
    def count(self) -> int:
        """Number of triples averaged so far."""
        return self._count

    @property
    def baseline(self) -> np.ndarray:
        """The baseline (roll0, pitch0, twist0) [rad].

        Raises
        ------
        DanceMpcError
            If calibration is not complete.
        """
        if self._baseline is None:
            raise DanceMpcError(
                f"calibration not complete: {self._count} of {self.n_samples} samples"
            )
        return self._baseline.copy()

    def relative(self, angles: np.ndarray) -> np.ndarray:
        """Angles relative to the baseline, ``angles - baseline`` [rad] (any shape (..., 3))."""
        baseline = self._baseline
        if baseline is None:
            return self.baseline  # raises: not calibrated
        return np.asarray(angles, dtype=float) - baseline


def deadband(
    relative_rad: np.ndarray, thresholds_rad: np.ndarray, mode: str = "zero"
) -> np.ndarray:
    """Eq. (11): zero the components whose magnitude is within the jitter threshold.

    Parameters
    ----------
    relative_rad
        Relative angles (..., 3) [rad].
    thresholds_rad
        Thresholds p, q, m (3,) or broadcastable [rad], >= 0.
    mode
        ``"zero"``: ``x`` if ``|x| > p`` else 0 (the paper). ``"shrink"``: ``sign(x) (|x| - p)``
        where ``|x| > p`` else 0 (continuous).
    """
    x = np.asarray(relative_rad, dtype=float)
    p = np.asarray(thresholds_rad, dtype=float)
    if np.any(p < 0.0):
        raise DanceMpcError(f"deadband: thresholds must be >= 0, got {p!r}")
    outside = np.abs(x) > p
    if mode == "zero":
        return np.where(outside, x, 0.0)
    if mode == "shrink":
        return np.where(outside, np.sign(x) * (np.abs(x) - p), 0.0)
    raise DanceMpcError(f"deadband: mode must be 'zero' or 'shrink', got {mode!r}")


def deadband_vector(
    relative_rad: np.ndarray, thresholds_rad: list[float], mode: str = "zero"
) -> np.ndarray:
    """:func:`deadband` of one (3,) vector on Python floats, the same values (a tick's).

    ``thresholds_rad`` are checked once by the caller (with :func:`deadband`); a mode other
    than ``"zero"`` is ``"shrink"``.
    """
    zero = mode == "zero"
    out = []
    for x, p in zip(np.asarray(relative_rad, dtype=float).tolist(), thresholds_rad, strict=True):
        if abs(x) > p:
            out.append(x if zero else math.copysign(abs(x) - p, x))
        else:
            out.append(0.0)
    return np.array(out)
