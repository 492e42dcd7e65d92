"""The linear plant against an independent fine-step integration of its continuous model.

The plant (``dancempc.robot.linear``) steps a control tick at once: motor law in closed form,
torso by exact zero-order hold, stacked transition matrices. The reference here integrates the
same continuous-time equations with ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-11), written
out from the config's parameters, not from the plant's matrices:

- wheels ``dw/dt = (w_cmd - w) / tau``, scaled as a vector to ``|dw/dt| <= wheel_accel_limit``,
  ``w_cmd`` the tick's world command turned into the body frame at the tick's start heading,
  through the drive's Jacobian, saturated to the speed limit;
- body twist ``v = pinv(J) w``, body acceleration ``pinv(J) dw/dt`` plus the centripetal term
  ``(-omega vy, omega vx)`` of a turning base (continuous);
- torso per axis ``I th'' + D th' + (K - m g l) th = u``, roll ``u = -h fy + m l ay``, pitch
  ``u = h fx - m l ax``, twist ``u = tz - I alpha``;
- pose ``d(x, y)/dt = R(theta) (vx, vy)``, ``d theta/dt = omega``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from dancempc.config import ExperimentConfig, load_dict
from dancempc.robot.linear import GRAVITY_MPS2, LinearPlant

QUIET_IMU = {
    "gyro_noise_radps": 0.0,
    "acc_noise_mps2": 0.0,
    "gyro_bias_radps": (0.0, 0.0, 0.0),
    "acc_bias_mps2": (0.0, 0.0, 0.0),
}
TICK_S = 0.02
TORSO_ATOL_RAD = 1e-10
"""Torso angle error when the base does not move (exact ZOH of a held force)."""
TORSO_RATE_ATOL_RADPS = 1e-9


def _config(drive: str = "omni3", **extra) -> ExperimentConfig:
    data = {
        "name": "linear_plant_test",
        "reference": {"routine": [{"step": "CCL", "duration_s": 2.0}]},
        "plant": {"kind": "linear"},
        "drive": {"kind": drive},
        "imu": QUIET_IMU,
    }
    data.update(extra)
    return load_dict(data)


class Reference:
    """The continuous model, integrated tick by tick with solve_ivp (independent of the plant)."""

    def __init__(self, config: ExperimentConfig) -> None:
        p, d = config.plant.linear, config.drive
        self.inertia = np.array(p.inertia_kgm2)
        self.damping = np.array(p.damping_nms_per_rad)
        mgl = p.torso_mass_kg * GRAVITY_MPS2 * p.com_height_m
        k = np.array(p.stiffness_nm_per_rad)
        self.k_eff = k - np.array([mgl, mgl, 0.0])
        self.ml = p.torso_mass_kg * p.com_height_m
        self.h = p.handle_height_m
        r = d.wheel_radius_m
        if d.kind == "omni3":
            ang = np.deg2rad([90.0, 210.0, 330.0])
            jac = np.column_stack([-np.sin(ang), np.cos(ang), np.full(3, d.base_radius_m)])
        elif d.kind == "mecanum4":
            s = d.half_length_m + d.half_width_m
            jac = np.array([[1, -1, -s], [1, 1, s], [1, 1, -s], [1, -1, s]], dtype=float)
        else:
            jac = np.array([[1.0, 0.0, -d.half_width_m], [1.0, 0.0, d.half_width_m]])
        self.jac = jac / r
        self.pinv = np.linalg.pinv(self.jac)
        self.n_wheels = self.jac.shape[0]
        self.w_max = d.wheel_speed_limit_radps
        self.a_max = d.wheel_accel_limit_radps2
        self.tau = d.motor_time_constant_s
        # state: x, y, theta, wheels, torso angles (3), torso rates (3)
        self.state = np.zeros(3 + self.n_wheels + 6)

    def _wheel_accel(self, w: np.ndarray, w_cmd: np.ndarray) -> np.ndarray:
        wdot = (w_cmd - w) / self.tau
        peak = np.max(np.abs(wdot))
        return wdot * (self.a_max / peak) if peak > self.a_max else wdot

    def tick(self, cmd_world, force_body) -> None:
        theta = self.state[2]
        c, s = math.cos(theta), math.sin(theta)
        cmd_body = np.array(
            [c * cmd_world[0] + s * cmd_world[1], -s * cmd_world[0] + c * cmd_world[1],
             cmd_world[2]]
        )  # fmt: skip
        w_cmd = self.jac @ cmd_body
        peak = np.max(np.abs(w_cmd))
        if peak > self.w_max:
            w_cmd = w_cmd * (self.w_max / peak)
        fx, fy, tz = force_body
        nw = self.n_wheels

        def rhs(_t, z):
            th = z[2]
            w = z[3 : 3 + nw]
            ang, rate = z[3 + nw : 6 + nw], z[6 + nw :]
            wdot = self._wheel_accel(w, w_cmd)
            v = self.pinv @ w
            ax, ay, alpha = self.pinv @ wdot
            ax, ay = ax - v[2] * v[1], ay + v[2] * v[0]  # the turning base's centripetal term
            u = np.array([-self.h * fy + self.ml * ay, self.h * fx - self.ml * ax,
                          tz - self.inertia[2] * alpha])  # fmt: skip
            acc = (u - self.damping * rate - self.k_eff * ang) / self.inertia
            ct, st_ = math.cos(th), math.sin(th)
            return np.concatenate(
                [[ct * v[0] - st_ * v[1], st_ * v[0] + ct * v[1], v[2]], wdot, rate, acc]
            )

        sol = solve_ivp(rhs, (0.0, TICK_S), self.state, method="DOP853", rtol=1e-11,
                        atol=1e-13)  # fmt: skip
        assert sol.success
        self.state = sol.y[:, -1]

    @property
    def wheels(self) -> np.ndarray:
        return self.state[3 : 3 + self.n_wheels]

    @property
    def torso(self) -> np.ndarray:
        return self.state[3 + self.n_wheels : 6 + self.n_wheels]

    @property
    def torso_rate(self) -> np.ndarray:
        return self.state[6 + self.n_wheels :]


def _run_both(config, commands, forces):
    plant = LinearPlant(config, np.random.default_rng(0))
    ref = Reference(config)
    worst = {"pose": 0.0, "heading": 0.0, "wheels": 0.0, "torso": 0.0, "torso_rate": 0.0}
    for cmd, force in zip(commands, forces, strict=True):
        plant.step(np.array(cmd), np.array(force), TICK_S)
        ref.tick(cmd, force)
        st_ = plant.state
        worst["pose"] = max(worst["pose"], float(np.max(np.abs(st_.pose[:2] - ref.state[:2]))))
        worst["heading"] = max(worst["heading"], abs(st_.pose[2] - ref.state[2]))
        worst["wheels"] = max(
            worst["wheels"], float(np.max(np.abs(st_.wheel_speeds_radps - ref.wheels)))
        )
        worst["torso"] = max(worst["torso"], float(np.max(np.abs(st_.torso_rad - ref.torso))))
        worst["torso_rate"] = max(
            worst["torso_rate"], float(np.max(np.abs(st_.torso_rate_radps - ref.torso_rate)))
        )
    return plant, ref, worst


def test_torso_zero_order_hold_is_exact():
    """Base at rest, a force held per tick: the ZOH torso equals the fine integration."""
    config = _config()
    rng = np.random.default_rng(1)
    forces = [tuple(rng.uniform(-40.0, 40.0, 2)) + (rng.uniform(-5.0, 5.0),) for _ in range(60)]
    _, ref, worst = _run_both(config, [(0.0, 0.0, 0.0)] * 60, forces)
    assert np.max(np.abs(ref.torso)) > 1e-3  # the pushes did tilt the torso
    assert worst["torso"] <= TORSO_ATOL_RAD
    assert worst["torso_rate"] <= TORSO_RATE_ATOL_RADPS
    assert worst["pose"] == 0.0 and worst["wheels"] == 0.0


# Whole plant, base moving. Wheels and heading are exact (closed-form motor law and its exact
# time integral). The torso holds the base's acceleration per plant step at its exact mean over
# the 1 ms step where the reference feeds it continuously, and the position uses each step's mean
# twist at its mid heading: small errors, bounded here. Tolerances: measured worst cases over 45
# random 1-75-tick runs (omni3, mecanum4, differential), times ~10:
WHOLE_TOL = {
    "wheels": 2e-9,  # [rad/s] (measured 1.8e-10: the reference's own error at the ramp's end)
    "heading": 1e-11,  # [rad] (measured 2.9e-13)
    "pose": 2e-7,  # [m] (measured 2.1e-8)
    "torso": 3e-6,  # [rad] (measured 2.6e-7, against tilts of up to 4.5e-2 rad)
    "torso_rate": 4e-5,  # [rad/s] (measured 3.9e-6)
}

command = st.tuples(
    st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-3.0, 3.0)
)  # beyond the wheel limits too: saturation and the acceleration ramp are exercised
force = st.tuples(st.floats(-40.0, 40.0), st.floats(-40.0, 40.0), st.floats(-5.0, 5.0))


@settings(max_examples=12, deadline=None)
@given(
    drive=st.sampled_from(["omni3", "mecanum4", "differential"]),
    segments=st.lists(st.tuples(command, force, st.integers(1, 15)), min_size=2, max_size=5),
    theta0=st.floats(-math.pi, math.pi),
)
def test_whole_plant_agrees_with_fine_integration(drive, segments, theta0):
    """Commands held for 1-15 ticks each (steps, saturation, ramps): plant == reference."""
    config = _config(drive)
    commands, forces = [], []
    for cmd, f, ticks in segments:
        commands += [cmd] * ticks
        forces += [f] * ticks
    plant = LinearPlant(config, np.random.default_rng(0))
    ref = Reference(config)
    plant.reset(np.array([0.3, -0.2, theta0]))
    ref.state[:3] = [0.3, -0.2, theta0]
    for cmd, f in zip(commands, forces, strict=True):
        plant.step(np.array(cmd), np.array(f), TICK_S)
        ref.tick(cmd, f)
        st_ = plant.state
        assert np.max(np.abs(st_.wheel_speeds_radps - ref.wheels)) <= WHOLE_TOL["wheels"]
        assert abs(st_.pose[2] - ref.state[2]) <= WHOLE_TOL["heading"]
        assert np.max(np.abs(st_.pose[:2] - ref.state[:2])) <= WHOLE_TOL["pose"]
        assert np.max(np.abs(st_.torso_rad - ref.torso)) <= WHOLE_TOL["torso"]
        assert np.max(np.abs(st_.torso_rate_radps - ref.torso_rate)) <= WHOLE_TOL["torso_rate"]


@pytest.mark.parametrize("drive", ["omni3", "mecanum4", "differential"])
def test_wheels_never_exceed_their_limits(drive):
    """Whatever the command (huge, reversing, NaN), |w| and |dw/dt| stay within the limits."""
    config = _config(drive)
    plant = LinearPlant(config, np.random.default_rng(0))
    rng = np.random.default_rng(2)
    limit, a_max = plant.drive.wheel_speed_limit_radps, plant.drive.wheel_accel_limit_radps2
    for k in range(200):
        cmd = rng.uniform(-5.0, 5.0, 3) * (10.0 if k % 7 == 0 else 1.0)
        if k % 31 == 0:
            cmd[k % 3] = math.nan
        plant.step(cmd, np.zeros(3), TICK_S)
        state = plant.state
        assert np.all(np.isfinite(state.pose))
        assert np.max(np.abs(state.wheel_speeds_radps)) <= limit * (1 + 1e-12)
        assert np.max(np.abs(state.wheel_accels_radps2)) <= a_max * (1 + 1e-9)


def test_imu_sees_the_torso_and_the_base():
    """Noise-free IMU: rates are the torso's plus the base's yaw; at rest +g along z."""
    config = _config()
    plant = LinearPlant(config, np.random.default_rng(0))
    samples = plant.step(np.zeros(3), np.zeros(3), TICK_S)
    assert len(samples) == round(TICK_S * config.imu.rate_hz)
    for s in samples:
        np.testing.assert_allclose(s.acc_mps2, [0.0, 0.0, GRAVITY_MPS2], atol=1e-12)
        np.testing.assert_allclose(s.gyro_radps, 0.0, atol=1e-12)
    for _ in range(50):
        samples = plant.step(np.array([0.0, 0.0, 0.5]), np.array([20.0, 0.0, 0.0]), TICK_S)
    state = plant.state
    last = samples[-1]
    assert last.t_s == pytest.approx(state.t_s, abs=1e-12)
    np.testing.assert_allclose(
        last.gyro_radps,
        [state.torso_rate_radps[0], state.torso_rate_radps[1],
         state.velocity[2] + state.torso_rate_radps[2]],
        atol=1e-12,
    )  # fmt: skip
    assert last.base_yaw_rate_radps == pytest.approx(state.velocity[2], abs=1e-12)
    # A forward push pitches the torso forward: gravity shows up along +x (sin pitch * g).
    assert state.torso_rad[1] > 0.0
    assert last.acc_mps2[0] == pytest.approx(-math.sin(state.torso_rad[1]) * GRAVITY_MPS2,
                                             rel=0.05)  # fmt: skip


@pytest.mark.parametrize("turn", [1.0, -1.0])
def test_a_turning_base_leans_the_torso_as_the_pinocchio_plant_does(turn):
    """Independent check against the Pinocchio plant (RNEA of the URDF): driving a circle at
    0.3 m/s and +-1.2 rad/s (centripetal 0.36 m/s^2 toward the centre; no wheel at its limit)
    leans the torso out of the turn by the same roll (within 2 %: the linear plant is linear
    about upright, Pinocchio is not) and the IMU feels the same mean lateral specific force
    (within 0.02 m/s^2). The linear plant had no centripetal term: roll 0 and no lateral
    specific force."""
    from dancempc.robot.plants import make_plant

    out = {}
    for kind in ("linear", "pinocchio"):
        plant = make_plant(_config(plant={"kind": kind}), np.random.default_rng(0))
        plant.reset(np.zeros(3))
        lateral = []
        for k in range(150):
            th = plant.state.pose[2]
            cmd = np.array([0.3 * math.cos(th), 0.3 * math.sin(th), 1.2 * turn])
            samples = plant.step(cmd, np.zeros(3), TICK_S)
            if k >= 100:
                lateral += [s.acc_mps2[1] for s in samples]
        out[kind] = (float(plant.state.torso_rad[0]), float(np.mean(lateral)))
    (roll_lin, acc_lin), (roll_pin, acc_pin) = out["linear"], out["pinocchio"]
    assert turn * roll_pin > 2e-3  # a left turn (+omega): the top leans right (+roll)
    assert roll_lin == pytest.approx(roll_pin, rel=0.02)
    assert turn * acc_pin > 0.33
    assert acc_lin == pytest.approx(acc_pin, abs=0.02)
