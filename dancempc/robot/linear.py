"""The fast linear plant: a drive-limited base and a linear spring-mounted torso per axis.

Per torso axis (roll, pitch, twist), with the waist joint as pivot::

    I th'' + D th' + (K - m g l) th = h F - m l a_base        (pitch: F = fx, a = ax)
    roll:  the same with F = -fy, a = -ay (a force to the left tilts the top to the left)
    twist: I psi'' + D psi' + K psi = tz - I alpha_base       (no gravity term)

``a_base`` is the waist's acceleration in the base frame: the change of the body twist plus the
centripetal term of a turning base, ``(dvx/dt - omega vy, dvy/dt + omega vx)`` (as the Pinocchio
plant's RNEA has it); the IMU's specific force and ``base_accel_body_mps2`` include it too.

How one :meth:`LinearPlant.step` (one control tick of ``n`` plant steps) is computed, with no
Python loop over the plant steps:

- the world-frame command is turned into the body frame once, at the tick's start heading (an
  onboard controller holds the tick's command), then into wheel speeds through the drive's
  Jacobian and saturated like :class:`~dancempc.robot.drive.MotorModel` does (the whole vector
  scaled to the speed limit; NaN or infinite wheel commands count as 0);
- the wheels follow the held command by the motor model's continuous-time law
  ``dw/dt = (w_cmd - w) / tau``, scaled as a whole so no wheel accelerates faster than
  ``wheel_accel_limit_radps2``, solved in closed form: the wheel vector moves on the straight line
  from its start to the command, first at the acceleration limit (a ramp) while that binds, then
  exponentially. No wheel exceeds either limit;
- the torso is discretised exactly (zero-order hold, :func:`dancempc.discretize.zoh`) at the
  plant rate with the base's mean acceleration over each plant step held as its input (the
  centripetal term ``omega v`` is bilinear in the twist's start and change: its mean over a
  step is exact for the ramp and to O(dt^2 / tau^2) on the motor lag); the ``n`` steps are one
  product with the stacked transition matrices (precomputed once per ``n``);
- the base pose is integrated per plant step with the step's mean body twist at its mid heading.

The IMU sits at ``imu_height_m`` above the waist on the torso; its specific force includes
gravity, the base's acceleration and the torso's angular acceleration (small-angle kinematics,
full rotation of gravity). Every ``plant.rate_hz / imu.rate_hz`` plant steps the same
:class:`~dancempc.robot.imu.ImuModel` as the Pinocchio plant's samples it.
"""

from __future__ import annotations

import cmath
import math
import operator

import numpy as np

from dancempc.config import ExperimentConfig
from dancempc.discretize import zoh
from dancempc.robot.base import PlantState
from dancempc.robot.drive import Drive, MotorModel
from dancempc.robot.imu import ImuModel
from dancempc.types import ImuSample

__all__ = ["GRAVITY_MPS2", "LinearPlant"]

GRAVITY_MPS2 = 9.80665

_TOEPLITZ_MAX = 100
"""Plant steps per tick up to which the acceleration response is one tensor product."""

# Layout of the vector z the fused matrix multiplies: torso state x_0 (6), torso input of the
# held force (3), change of body twist from start to command dv (3), start yaw rate omega_0 (1),
# the products of the centripetal term omega v (6): omega_0 v0x, omega_0 v0y, omega_0 dvx +
# d_omega v0x, omega_0 dvy + d_omega v0y, d_omega dvx, d_omega dvy (v0: start body velocity).
_X, _UF, _DV, _W0, _C, _NZ = 0, 6, 9, 12, 13, 19
_SAMPLE_ROWS = 11
"""Per IMU sample: roll, pitch, level specific force x, y, gyro x, y, z, base accel x, y, alpha,
base yaw rate."""


class _Powers:
    """Torso transition terms over 0..n plant steps (cached per n).

    ``x_k = P[k] x_0 + F[k] u_force + G[k] d`` where the per-step torso input is
    ``u_force + rate_j d`` (``G`` depends on the profile's rates, see :meth:`accel_response`).
    """

    def __init__(self, a_d: np.ndarray, b_d: np.ndarray, n: int) -> None:
        powers = [np.eye(6)]
        for _ in range(n):
            powers.append(a_d @ powers[-1])
        self.p = np.array(powers)  # (n + 1, 6, 6)
        self.pb = self.p[:n] @ b_d  # A^m B for m = 0..n-1, (n, 6, 3)
        self.f = np.concatenate([np.zeros((1, 6, 3)), np.cumsum(self.pb, axis=0)])
        self.toeplitz: np.ndarray | None = None
        if n <= _TOEPLITZ_MAX:
            t = np.zeros((n + 1, n, 6, 3))  # t[k, j] = A^(k-1-j) B for j < k
            for k in range(1, n + 1):
                t[k, :k] = self.pb[k - 1 :: -1]
            self.toeplitz = t
        self.a_d = a_d
        self.b_d = b_d

    def accel_response(self, rate: np.ndarray) -> np.ndarray:
        """``G[k] = sum_{j<k} rate_j A^(k-1-j) B`` for k = 0..n, (n + 1, 6, 3)."""
        if self.toeplitz is not None:
            return np.tensordot(self.toeplitz, rate, axes=([1], [0]))
        out = np.zeros((rate.shape[0] + 1, 6, 3))
        for k, r in enumerate(rate.tolist()):
            out[k + 1] = self.a_d @ out[k] + r * self.b_d
        return out


class _Profile:
    """What a tick of ``n`` plant steps needs from a wheel-fraction profile, precomputed.

    ``fraction[k]`` is how far the wheels got from their start toward the command after ``k``
    plant steps (0..n). :meth:`fused` gives the matrix that maps the vector ``z`` (layout above)
    to the end torso state, the mid headings of the steps and the IMU's true inputs.
    """

    def __init__(self, plant: LinearPlant, fraction: np.ndarray, integral: np.ndarray) -> None:
        n = fraction.shape[0] - 1
        dt = plant.dt_s
        self.n = n
        self.dt = dt
        self.imu_height = plant._params.imu_height_m
        self.fraction = fraction
        self.end = float(fraction[-1])
        self.rate = np.diff(fraction) / dt  # mean d(fraction)/dt per plant step [1/s]
        self.rate_end = float(self.rate[-1])
        mid = np.diff(integral) / dt  # mean fraction over each plant step (exact)
        f0, f1 = fraction[:-1], fraction[1:]
        # mean fraction squared over each step: exact where the fraction is linear (the ramp)
        self.mid = mid
        self.mid_sq = (f0 * f0 + f0 * f1 + f1 * f1) / 3.0
        # Mid heading of step k (1-based) = theta0 + heading_a[k] omega0 + heading_b[k] d_omega.
        cum = integral / dt
        self.heading_a = dt * (np.arange(n) + 0.5)
        self.heading_b = dt * (cum[:-1] + 0.5 * mid)
        self.heading_end = (dt * n, float(integral[-1]))
        # Sums of e^{i mid heading} times 1 and times the mean fraction of each step.
        self.basis = np.column_stack([np.ones(n), mid]).astype(complex)
        powers = plant._powers(n)
        accel = powers.accel_response(self.rate) @ plant._accel_input  # (n + 1, 6, 3)
        rows = np.zeros((n + 1, 6, _NZ))
        rows[:, :, _X:_UF] = powers.p
        rows[:, :, _UF:_DV] = powers.f
        rows[:, :, _DV:_W0] = accel
        # centripetal (cx, cy) = (-omega vy, omega vx): each product's profile over the steps
        for col, profile in ((_C, np.ones(n)), (_C + 2, mid), (_C + 4, self.mid_sq)):
            resp = powers.accel_response(profile) @ plant._accel_input  # (n + 1, 6, 3)
            rows[:, :, col] = resp[:, :, 1]  # omega vx -> cy
            rows[:, :, col + 1] = -resp[:, :, 0]  # omega vy -> -cx
        self.torso_rows = rows  # x_k = torso_rows[k] @ z
        self._fused: dict[int, tuple[np.ndarray, list[int], list[float]]] = {}

    def fused(self, first: int, every: int) -> tuple[np.ndarray, list[int], list[float]]:
        """The fused matrix, the IMU's plant steps (1-based) and their times in the tick (cached).

        Rows: end torso state (6), mid heading - theta0 of each step (n), then per IMU sample the
        ``_SAMPLE_ROWS`` quantities. Accelerations are the means over the sample's plant step.
        """
        cached = self._fused.get(first)
        if cached is not None:
            return cached
        n, dt, h = self.n, self.dt, self.imu_height
        idx = list(range(first, n + 1, every))
        fused = np.zeros((6 + n + _SAMPLE_ROWS * len(idx), _NZ))
        rows = self.torso_rows
        fused[:6] = rows[n]
        fused[6 : 6 + n, _W0] = self.heading_a
        fused[6 : 6 + n, _DV + 2] = self.heading_b
        unit = np.eye(_NZ)
        for j, i in enumerate(idx):
            rate = float(self.rate[i - 1])
            roll_acc = (rows[i, 1] - rows[i - 1, 1]) / dt
            pitch_acc = (rows[i, 3] - rows[i - 1, 3]) / dt
            m, q = float(self.mid[i - 1]), float(self.mid_sq[i - 1])
            ax = rate * unit[_DV] - (unit[_C + 1] + m * unit[_C + 3] + q * unit[_C + 5])
            ay = rate * unit[_DV + 1] + unit[_C] + m * unit[_C + 2] + q * unit[_C + 4]
            alpha = rate * unit[_DV + 2]
            yaw = unit[_W0] + float(self.fraction[i]) * unit[_DV + 2]
            fused[6 + n + _SAMPLE_ROWS * j : 6 + n + _SAMPLE_ROWS * (j + 1)] = [
                rows[i, 0],  # roll
                rows[i, 2],  # pitch
                ax + h * pitch_acc,  # specific force in the base's level frame, x (no gravity)
                ay - h * roll_acc,  # ... y
                rows[i, 1],  # gyro x = roll rate
                rows[i, 3],  # gyro y = pitch rate
                yaw + rows[i, 5],  # gyro z = base yaw rate + twist rate
                ax,
                ay,
                alpha,
                yaw,
            ]
        cached = (fused, idx, [i * dt for i in idx])
        self._fused[first] = cached
        return cached


class LinearPlant:
    """Linear torso on springs over a drive-limited base (implements :class:`Plant`).

    Parameters
    ----------
    config
        The experiment; uses ``plant``, ``drive`` and ``imu``.
    rng
        Random generator for the IMU.
    """

    def __init__(self, config: ExperimentConfig, rng: np.random.Generator) -> None:
        p = config.plant.linear
        self.config = config
        self.dt_s = 1.0 / config.plant.rate_hz
        self._imu_every = round(config.plant.rate_hz / config.imu.rate_hz)
        self.drive = Drive(config.drive)
        self.motors = MotorModel(self.drive)
        self.imu = ImuModel(config.imu, rng)
        mgl = p.torso_mass_kg * GRAVITY_MPS2 * p.com_height_m
        ml = p.torso_mass_kg * p.com_height_m
        self.effective_stiffness = np.array(
            [
                p.stiffness_nm_per_rad[0] - mgl,
                p.stiffness_nm_per_rad[1] - mgl,
                p.stiffness_nm_per_rad[2],
            ]
        )
        if np.any(self.effective_stiffness <= 0.0):
            raise ValueError(
                "plant.linear.stiffness_nm_per_rad must exceed m g l = "
                f"{mgl:.1f} N m/rad for roll and pitch, or the torso falls over"
            )
        inertia = np.array(p.inertia_kgm2)
        self._inertia = inertia
        self._params = p
        # Torso input per axis (roll, pitch, twist): u = gain_force * F + gain_accel * a, where
        # F = (fy, fx, tz) and a = (ay, ax, alpha) are the body-frame force and base acceleration.
        self._gain_force = [-p.handle_height_m, p.handle_height_m, 1.0]
        self._gain_accel = [ml, -ml, -float(inertia[2])]
        # Stacked torso state x = (roll, roll rate, pitch, pitch rate, twist, twist rate).
        a_d = np.zeros((6, 6))
        b_d = np.zeros((6, 3))
        for axis in range(3):
            a_c = np.array(
                [
                    [0.0, 1.0],
                    [
                        -self.effective_stiffness[axis] / inertia[axis],
                        -p.damping_nms_per_rad[axis] / inertia[axis],
                    ],
                ]
            )
            b_c = np.array([[0.0], [1.0 / inertia[axis]]])
            ad, bd = zoh(a_c, b_c, self.dt_s)
            a_d[2 * axis : 2 * axis + 2, 2 * axis : 2 * axis + 2] = ad
            b_d[2 * axis : 2 * axis + 2, axis] = bd[:, 0]
        self._a_d = a_d
        self._b_d = b_d
        # Torso input (roll, pitch, twist) of a body-twist change dv = (vx, vy, omega).
        self._accel_input = np.array(
            [
                [0.0, self._gain_accel[0], 0.0],
                [self._gain_accel[1], 0.0, 0.0],
                [0.0, 0.0, self._gain_accel[2]],
            ]
        )
        self._powers_cache: dict[int, _Powers] = {}
        self._lag_profiles: dict[int, _Profile] = {}
        self._jac_rows = self.drive.jacobian_body.tolist()
        self._pinv_rows = np.linalg.pinv(self.drive.jacobian_body).tolist()
        self._speed_limit = float(self.drive.wheel_speed_limit_radps)
        self._accel_limit = float(self.drive.wheel_accel_limit_radps2)
        self._tau = float(config.drive.motor_time_constant_s)
        self.reset(np.zeros(3))
        # Precompute the control tick's profile (the closed loop steps one tick at a time).
        n_tick = round(config.dt_s / self.dt_s)
        if n_tick > 0:
            self._profile(0.0, n_tick).fused(self._imu_every, self._imu_every)

    def linearize(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Continuous-time torso model ``x' = A x + B_accel a + B_force f`` about upright.

        States: (roll, pitch, twist) [rad] and their rates [rad/s]. Inputs: the base's body-frame
        acceleration (ax [m/s^2], ay [m/s^2], alpha [rad/s^2]) and the handle force (fx [N],
        fy [N], tz [N m]).
        """
        p = self._params
        inv_i = 1.0 / self._inertia
        a = np.zeros((6, 6))
        a[:3, 3:] = np.eye(3)
        a[3:, :3] = np.diag(-self.effective_stiffness * inv_i)
        a[3:, 3:] = np.diag(-np.array(p.damping_nms_per_rad) * inv_i)
        ml = p.torso_mass_kg * p.com_height_m
        b_accel = np.zeros((6, 3))
        b_accel[3, 1] = ml * inv_i[0]  # roll <- +m l ay
        b_accel[4, 0] = -ml * inv_i[1]  # pitch <- -m l ax
        b_accel[5, 2] = -self._inertia[2] * inv_i[2]  # twist <- -I alpha
        b_force = np.zeros((6, 3))
        b_force[3, 1] = -p.handle_height_m * inv_i[0]  # roll <- -h fy
        b_force[4, 0] = p.handle_height_m * inv_i[1]  # pitch <- +h fx
        b_force[5, 2] = inv_i[2]
        return a, b_accel, b_force

    # ------------------------------------------------------------------ Plant protocol

    def reset(self, pose0: np.ndarray) -> PlantState:
        """Put the robot at rest at ``pose0``, torso upright."""
        self._k = 0
        self._pose = [float(v) for v in pose0]
        self._vel = [0.0, 0.0, 0.0]
        self._acc = [0.0, 0.0, 0.0]
        self._x = [0.0] * 6  # stacked torso state, see __init__
        n_wheels = self.drive.n_wheels
        self._wheels = [0.0] * n_wheels
        self._wheel_acc = [0.0] * n_wheels
        return self.state

    @property
    def t_s(self) -> float:
        """Plant time [s]."""
        return self._k * self.dt_s

    @property
    def state(self) -> PlantState:
        """Current true state."""
        x = self._x
        return PlantState(
            t_s=self.t_s,
            pose=np.array(self._pose),
            velocity=np.array(self._vel),
            accel=np.array(self._acc),
            torso_rad=np.array(x[0::2]),
            torso_rate_radps=np.array(x[1::2]),
            wheel_speeds_radps=np.array(self._wheels),
            wheel_accels_radps2=np.array(self._wheel_acc),
        )

    def step(
        self, cmd_world: np.ndarray, handle_force_body: np.ndarray, duration_s: float
    ) -> list[ImuSample]:
        """Advance ``duration_s`` under a world-frame velocity command and a handle force."""
        n = round(duration_s / self.dt_s)
        if n <= 0:
            return []
        dt = self.dt_s
        theta0 = self._pose[2]
        c, s = math.cos(theta0), math.sin(theta0)
        cx, cy, cw = _floats(cmd_world)
        bx, by = c * cx + s * cy, -s * cx + c * cy
        # Wheels: the held command, saturated, reached along a line (a fraction of the way).
        w_cmd = [r0 * bx + r1 * by + r2 * cw for r0, r1, r2 in self._jac_rows]
        if not math.isfinite(sum(w_cmd)):
            w_cmd = [w if math.isfinite(w) else 0.0 for w in w_cmd]
        peak = max(map(abs, w_cmd))
        if peak > self._speed_limit:
            scale = self._speed_limit / peak
            w_cmd = [w * scale for w in w_cmd]
        w0 = self._wheels
        err = [a - b for a, b in zip(w_cmd, w0)]  # noqa: B905 - same length
        prof = self._profile(max(map(abs, err)), n)
        dv = [sum(map(operator.mul, row, err)) for row in self._pinv_rows]  # body twist change
        v0 = [sum(map(operator.mul, row, w0)) for row in self._pinv_rows]
        gf = self._gain_force
        fx, fy, tz = _floats(handle_force_body)
        every = self._imu_every
        k0 = self._k
        fused, idx, t_in_tick = prof.fused(every - k0 % every, every)
        w0r, dw = v0[2], dv[2]
        centripetal = [
            w0r * v0[0], w0r * v0[1], w0r * dv[0] + dw * v0[0], w0r * dv[1] + dw * v0[1],
            dw * dv[0], dw * dv[1],
        ]  # fmt: skip
        z = self._x + [gf[0] * fy, gf[1] * fx, gf[2] * tz] + dv + [w0r] + centripetal
        y = fused @ np.array(z)
        # Base pose: mean body twist of each step at its mid heading (sums of e^{i heading}).
        s0, s1 = (np.exp(1j * y[6 : 6 + n]) @ prof.basis).tolist()
        rot0 = cmath.exp(1j * theta0)
        s0, s1 = rot0 * s0, rot0 * s1
        vx0, vy0, dvx, dvy = v0[0], v0[1], dv[0], dv[1]
        pose = self._pose
        pose[0] += dt * (vx0 * s0.real + dvx * s1.real - vy0 * s0.imag - dvy * s1.imag)
        pose[1] += dt * (vx0 * s0.imag + dvx * s1.imag + vy0 * s0.real + dvy * s1.real)
        pose[2] = theta0 + prof.heading_end[0] * v0[2] + prof.heading_end[1] * dv[2]
        f_end = prof.end
        ve = [a + f_end * b for a, b in zip(v0, dv)]  # noqa: B905 - same length
        ce, se = math.cos(pose[2]), math.sin(pose[2])
        vel = [ce * ve[0] - se * ve[1], se * ve[0] + ce * ve[1], ve[2]]
        span = n * dt
        self._acc = [(a - b) / span for a, b in zip(vel, self._vel)]  # noqa: B905
        self._vel = vel
        self._wheels = [w + f_end * e for w, e in zip(w0, err)]  # noqa: B905 - same length
        self._wheel_acc = [prof.rate_end * e for e in err]
        values = y.tolist()
        self._x = values[:6]
        self._k = k0 + n
        if not idx:
            return []
        return self._measure(k0 * dt, t_in_tick, values[6 + n :])

    # ------------------------------------------------------------------ internals

    def _profile(self, distance: float, n: int) -> _Profile:
        """The wheel-fraction profile of a tick of ``n`` plant steps.

        ``distance`` is the largest wheel error |w_cmd - w0| [rad/s]. Continuous-time motor law:
        a ramp at the acceleration limit while ``distance_left / tau`` exceeds it, then the
        first-order lag ``exp(-t / tau)``; without the ramp the profile does not depend on
        ``distance`` and is cached. Both the fraction and its time integral are exact.
        """
        a_max, tau = self._accel_limit, self._tau
        t = np.arange(n + 1) * self.dt_s
        if distance <= a_max * tau or distance == 0.0:
            prof = self._lag_profiles.get(n)
            if prof is None:
                if tau > 0.0:
                    lag = -np.expm1(-t / tau)
                    prof = _Profile(self, lag, t - tau * lag)
                else:  # no lag and nothing to reach: any profile (the change is zero)
                    prof = _Profile(self, np.minimum(t / self.dt_s, 1.0), t)
                self._lag_profiles[n] = prof
            return prof
        t_ramp = (distance - a_max * tau) / a_max  # time at the acceleration limit [s]
        slope = a_max / distance  # fraction per second on the ramp
        t_in = np.minimum(t, t_ramp)
        fraction = slope * t_in
        integral = 0.5 * slope * t_in * t_in
        after = np.maximum(t - t_ramp, 0.0)
        if tau > 0.0:
            lag = -np.expm1(-after / tau)  # the exponential tail, from the ramp's end
            left = a_max * tau / distance  # fraction left at the ramp's end
            fraction = fraction + left * lag
            integral = integral + (1.0 - left) * after + left * (after - tau * lag)
        else:
            fraction = np.where(t <= t_ramp, fraction, 1.0)
            integral = integral + after
        return _Profile(self, fraction, integral)

    def _powers(self, n: int) -> _Powers:
        """Torso transition terms for ticks of ``n`` plant steps (cached)."""
        powers = self._powers_cache.get(n)
        if powers is None:
            powers = self._powers_cache[n] = _Powers(self._a_d, self._b_d, n)
        return powers

    def _measure(self, t0_s: float, t_in_tick: list[float], values: list[float]) -> list[ImuSample]:
        """IMU samples from the fused rows (``_SAMPLE_ROWS`` values per sample)."""
        samples: list[ImuSample] = []
        g = GRAVITY_MPS2
        measure = self.imu.measure
        for j, t in enumerate(t_in_tick):
            roll, pitch, f0, f1, gx, gy, gz, ax, ay, alpha, yaw = values[
                _SAMPLE_ROWS * j : _SAMPLE_ROWS * (j + 1)
            ]
            cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
            # Torso orientation in the level frame: Ry(pitch) @ Rx(roll); the IMU sees R^T f
            # with f = (f0, f1, g) the level-frame specific force.
            sample = measure(
                t0_s + t,
                [gx, gy, gz],
                [
                    cp * f0 - sp * g,
                    sp * sr * f0 + cr * f1 + cp * sr * g,
                    sp * cr * f0 - sr * f1 + cp * cr * g,
                ],
                base_yaw_rate_radps=yaw,
                base_accel_body_mps2=[ax, ay, alpha],
            )
            if sample is not None:
                samples.append(sample)
        return samples


def _floats(values: np.ndarray | list[float]) -> list[float]:
    """A short vector as a list of Python floats."""
    if isinstance(values, np.ndarray) and values.dtype == np.float64:
        return values.tolist()
    return [float(v) for v in values]
