"""The Pinocchio plant: torso dynamics, IMU kinematics, linearisation, closed-loop behaviour."""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path
from unittest import mock

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from dancempc.config import ExperimentConfig, load_dict
from dancempc.errors import ConfigError
from dancempc.robot.drive import rotation_world_to_body
from dancempc.robot.linear import LinearPlant
from dancempc.robot.model import DancerModel, load_params
from dancempc.robot.pinocchio_plant import PinocchioPlant

REPO = Path(__file__).resolve().parents[1]
URDF = REPO / "models" / "dancer.urdf"
PARAMS = REPO / "models" / "dancer.yaml"
G = 9.80665
QUIET_IMU = {
    "gyro_noise_radps": 0.0,
    "acc_noise_mps2": 0.0,
    "gyro_bias_radps": (0.0, 0.0, 0.0),
}


def _config(**sections) -> ExperimentConfig:
    data = {"name": "model_test", "reference": {"routine": [{"step": "CCL"}]}}
    data.update(sections)
    return load_dict(data)


@cache
def _model(damping: tuple[float, float, float] | None = None) -> DancerModel:
    return DancerModel(URDF, PARAMS, damping_nms_per_rad=damping)


def _plant(damping=None, integrator="semi_implicit", imu=None, seed=0) -> PinocchioPlant:
    config = _config(
        plant={"kind": "pinocchio", "pinocchio": {"integrator": integrator}},
        imu=imu or QUIET_IMU,
    )
    return PinocchioPlant(config, np.random.default_rng(seed), model=_model(damping))


def _run(plant, seconds, cmd=(0.0, 0.0, 0.0), force=(0.0, 0.0, 0.0), every_s=0.02):
    """Step ``plant`` for ``seconds``; return times, torso angles (N, 3) and the IMU samples."""
    n = round(seconds / every_s)
    t, angles, samples = [], [], []
    for _ in range(n):
        samples += plant.step(np.array(cmd), np.array(force), every_s)
        state = plant.state
        t.append(state.t_s)
        angles.append(state.torso_rad)
    return np.array(t), np.array(angles), samples


ZERO_DAMPING = (0.0, 0.0, 0.0)


# ------------------------------------------------------------------------ model parameters


def test_parameters_from_crba_and_com_are_plausible_and_match_linear_defaults():
    """K - m g l, I and the handle height from CRBA/CoM agree with the linear plant's defaults."""
    torso = _model().torso_parameters()
    lin = _config().plant.linear
    mgl = lin.torso_mass_kg * G * lin.com_height_m
    np.testing.assert_allclose(torso.inertia_kgm2, lin.inertia_kgm2, rtol=0.01)
    np.testing.assert_allclose(
        torso.effective_stiffness_nm_per_rad,
        [lin.stiffness_nm_per_rad[0] - mgl, lin.stiffness_nm_per_rad[1] - mgl,
         lin.stiffness_nm_per_rad[2]],
        rtol=0.01,
    )  # fmt: skip
    assert torso.handle_height_m == pytest.approx(lin.handle_height_m, abs=1e-9)
    assert torso.imu_height_m == pytest.approx(lin.imu_height_m, abs=1e-9)
    assert np.all(torso.effective_stiffness_nm_per_rad > 0.0)
    assert np.all((torso.natural_frequency_hz > 1.0) & (torso.natural_frequency_hz < 4.0))


def test_urdf_check_rejects_a_stale_parameter_file(tmp_path):
    """A parameter file whose documented URDF values disagree with the URDF is refused."""
    text = PARAMS.read_text().replace("torso_mass_kg: 19.2", "torso_mass_kg: 25.0")
    bad = tmp_path / "dancer.yaml"
    bad.write_text(text)
    with pytest.raises(ConfigError, match="urdf_check.torso_mass_kg"):
        DancerModel(URDF, bad)
    assert load_params(PARAMS).urdf_check is not None


def test_unknown_parameter_key_is_rejected(tmp_path):
    bad = tmp_path / "dancer.yaml"
    bad.write_text(PARAMS.read_text() + "\nstifness: 3\n")
    with pytest.raises(ConfigError, match="stifness"):
        DancerModel(URDF, bad)


# ------------------------------------------------------------------------ dynamics


def _frequency_hz(t, x):
    """Frequency from the interpolated upward zero crossings of ``x(t)``."""
    idx = np.nonzero((x[:-1] < 0.0) & (x[1:] >= 0.0))[0]
    crossings = t[idx] - x[idx] * (t[idx + 1] - t[idx]) / (x[idx + 1] - x[idx])
    return (len(crossings) - 1) / (crossings[-1] - crossings[0])


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_free_oscillation_frequency(axis):
    """Undamped small oscillation has frequency sqrt((K - m g l) / I) / 2 pi within 2 %."""
    plant = _plant(damping=ZERO_DAMPING)
    torso = plant.torso_parameters()
    k = torso.stiffness_nm_per_rad[axis] - torso.gravity_stiffness_nm_per_rad[axis]
    expected = math.sqrt(k / torso.inertia_kgm2[axis]) / (2.0 * math.pi)
    tilt = np.zeros(3)
    tilt[axis] = 0.01
    plant.set_torso_state(tilt, np.zeros(3))
    t, angles, _ = _run(plant, 3.0, every_s=0.001)
    assert _frequency_hz(t, angles[:, axis]) == pytest.approx(expected, rel=0.02)
    # The other axes stay still (decoupled at upright).
    others = [i for i in range(3) if i != axis]
    assert np.max(np.abs(angles[:, others])) < 1e-3 * 0.01


def test_static_tilt_under_handle_force():
    """A constant force F at height h tilts by F h / (K - m g l) (roll: -F h / ...), within 2 %."""
    plant = _plant()
    torso = plant.torso_parameters()
    h = torso.handle_height_m
    k_eff = torso.effective_stiffness_nm_per_rad
    force = np.array([20.0, 15.0, 2.0])
    _, angles, _ = _run(plant, 3.0, force=force)
    expected = np.array([-force[1] * h / k_eff[0], force[0] * h / k_eff[1], force[2] / k_eff[2]])
    np.testing.assert_allclose(angles[-1], expected, rtol=0.02)
    assert angles[-1, 1] > 0.0  # a push from behind tilts the torso forward: positive pitch


def test_handle_force_is_in_the_body_frame_whatever_the_heading():
    """The same body-frame push tilts the torso alike at any heading."""
    a, b = _plant(), _plant()
    a.reset(np.array([0.0, 0.0, 0.0]))
    b.reset(np.array([1.0, -2.0, 2.5]))
    _, angles_a, _ = _run(a, 1.0, force=(20.0, 0.0, 0.0))
    _, angles_b, _ = _run(b, 1.0, force=(20.0, 0.0, 0.0))
    np.testing.assert_allclose(angles_a, angles_b, atol=1e-12)


def test_base_acceleration_tilts_the_torso_the_other_way():
    """A constant forward base acceleration a tilts the torso back by m l a / (K - m g l).

    The linear model (``linearize``: steady state ``-A^-1 B_accel a``) agrees within 2 %.
    """
    plant = _plant()
    accel = 0.3  # [m/s^2], well inside the wheel limits for 1.5 s
    angles = []
    for k in range(1500):
        plant.step(np.array([accel * k * 1e-3, 0.0, 0.0]), np.zeros(3), 1e-3)
        angles.append(plant.state.torso_rad)
    pitch = np.mean(np.array(angles)[-300:, 1])
    a_mat, b_accel, _ = plant.linearize()
    predicted = -np.linalg.solve(a_mat, b_accel @ np.array([accel, 0.0, 0.0]))
    torso = plant.torso_parameters()
    ml = torso.sprung_mass_kg[1] * torso.com_height_m[1]
    assert pitch < 0.0
    assert pitch == pytest.approx(predicted[1], rel=0.02)
    assert pitch == pytest.approx(-ml * accel / torso.effective_stiffness_nm_per_rad[1], rel=0.02)
    # ... and so does the fast linear plant's model, with its own (default) parameters.
    lin = LinearPlant(_config(plant={"kind": "linear"}), np.random.default_rng(0))
    a_lin, b_lin, _ = lin.linearize()
    assert pitch == pytest.approx(
        -np.linalg.solve(a_lin, b_lin @ np.array([accel, 0.0, 0.0]))[1], rel=0.02
    )


@pytest.mark.parametrize(("integrator", "seconds"), [("semi_implicit", 10.0), ("rk4", 2.0)])
def test_energy_is_conserved_without_damping(integrator, seconds):
    """With zero damping and no input the torso's energy drifts by < 0.5 % (10 s at 1 kHz)."""
    plant = _plant(damping=ZERO_DAMPING, integrator=integrator)
    q0 = np.array([0.03, -0.04, 0.05])
    plant.set_torso_state(q0, np.zeros(3))
    model = plant.model
    e0 = model.torso_energy_j(q0, np.zeros(3))
    energies = []
    for _ in range(round(seconds / 0.02)):
        plant.step(np.zeros(3), np.zeros(3), 0.02)
        s = plant.state
        energies.append(model.torso_energy_j(s.torso_rad, s.torso_rate_radps))
    assert np.max(np.abs(np.array(energies) - e0)) / e0 < 0.005


# ------------------------------------------------------------------------ linearisation


def _fd_jacobian(f, x0, eps):
    cols = []
    for i in range(len(x0)):
        dx = np.zeros(len(x0))
        dx[i] = eps
        cols.append((f(x0 + dx) - f(x0 - dx)) / (2.0 * eps))
    return np.column_stack(cols)


def test_linearisation_matches_finite_differences():
    """A, B_accel, B_force from RNEA derivatives equal central differences of the dynamics."""
    model = DancerModel(URDF, PARAMS)
    lin = model.linearize()
    zero = np.zeros(3)

    def accel(q=zero, v=zero, a_b=zero, force=zero):
        model.set_handle_force(force)
        out = model.torso_acceleration(q, v, zero, a_b)
        model.set_handle_force(None)
        return out

    np.testing.assert_allclose(lin.a[3:, :3], _fd_jacobian(lambda q: accel(q=q), zero, 1e-6),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(lin.a[3:, 3:], _fd_jacobian(lambda v: accel(v=v), zero, 1e-6),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(lin.b_accel[3:], _fd_jacobian(lambda a: accel(a_b=a), zero, 1e-4),
                               rtol=1e-6, atol=1e-8)  # fmt: skip
    np.testing.assert_allclose(lin.b_force[3:], _fd_jacobian(lambda f: accel(force=f), zero, 1e-3),
                               rtol=1e-6, atol=1e-8)  # fmt: skip
    np.testing.assert_array_equal(lin.a[:3, 3:], np.eye(3))


def test_linearised_step_response_matches_nonlinear():
    """For tilts under 3 deg, the linear model's step response is within 3 % of the simulation."""
    plant = _plant()
    torso = plant.torso_parameters()
    h, k_eff = torso.handle_height_m, torso.effective_stiffness_nm_per_rad
    target = np.deg2rad(2.2)  # static tilt of each axis; the overshoot peaks below 3 deg
    force = np.array([target * k_eff[1] / h, -target * k_eff[0] / h, target * k_eff[2]])
    dt = 1e-3
    t, angles, _ = _run(plant, 2.0, force=force, every_s=dt)
    assert np.max(np.abs(angles)) < np.deg2rad(3.0)
    a_mat, _, b_force = plant.linearize()
    n = a_mat.shape[0]
    big = np.zeros((n + 3, n + 3))
    big[:n, :n], big[:n, n:] = a_mat, b_force
    e = expm(big * dt)
    ad, bd = e[:n, :n], e[:n, n:]
    x = np.zeros(n)
    lin = []
    for _ in range(len(t)):
        x = ad @ x + bd @ force
        lin.append(x[:3].copy())
    lin = np.array(lin)
    for axis in range(3):
        err = np.max(np.abs(lin[:, axis] - angles[:, axis]))
        assert err / np.max(np.abs(angles[:, axis])) < 0.03, axis


# ------------------------------------------------------------------------ IMU


def test_imu_at_rest_reads_gravity_and_bias():
    """At rest: accelerometer +g along the IMU z within noise; gyro reads its bias."""
    imu = {"gyro_noise_radps": 0.002, "acc_noise_mps2": 0.02,
           "gyro_bias_radps": (0.003, -0.002, 0.001)}  # fmt: skip
    plant = _plant(imu=imu)
    _, _, samples = _run(plant, 2.0)
    assert len(samples) == 400
    acc = np.array([s.acc_mps2 for s in samples])
    gyro = np.array([s.gyro_radps for s in samples])
    tol_acc = 5.0 * 0.02 / math.sqrt(len(samples))
    tol_gyro = 5.0 * 0.002 / math.sqrt(len(samples))
    np.testing.assert_allclose(acc.mean(axis=0), [0.0, 0.0, G], atol=tol_acc)
    np.testing.assert_allclose(gyro.mean(axis=0), imu["gyro_bias_radps"], atol=tol_gyro)
    assert 0.5 * 0.02 < acc[:, 2].std() < 2.0 * 0.02


def test_imu_sees_tilt_and_rotation():
    """Tilted forward by p: the accelerometer reads (-g sin p, 0, g cos p); spinning: gyro z."""
    plant = _plant()
    _, angles, samples = _run(plant, 3.0, force=(30.0, 0.0, 0.0))
    pitch = angles[-1, 1]
    np.testing.assert_allclose(samples[-1].acc_mps2, [-G * math.sin(pitch), 0.0,
                                                      G * math.cos(pitch)], atol=1e-6)  # fmt: skip
    spin = _plant()
    _, _, samples = _run(spin, 1.0, cmd=(0.0, 0.0, 0.8))
    state = spin.state
    # The gyro sees the base's yaw rate plus the torso's own twist rate (still ringing a little).
    assert samples[-1].gyro_radps[2] == pytest.approx(
        state.velocity[2] + state.torso_rate_radps[2], rel=1e-6
    )
    assert samples[-1].base_yaw_rate_radps == pytest.approx(0.8, rel=1e-6)


def test_imu_agrees_with_the_linear_plant():
    """Both plants report the same IMU readings under the same push (within 2 % of the signal)."""
    cfg = _config(plant={"kind": "linear"}, imu=QUIET_IMU)
    lin = LinearPlant(cfg, np.random.default_rng(0))
    pin_plant = _plant()
    force = np.array([25.0, -10.0, 1.0])
    _, a_lin, s_lin = _run(lin, 1.5, force=force)
    _, a_pin, s_pin = _run(pin_plant, 1.5, force=force)
    np.testing.assert_allclose(a_pin, a_lin, atol=0.02 * np.max(np.abs(a_lin)))
    acc_lin = np.array([s.acc_mps2 for s in s_lin])
    acc_pin = np.array([s.acc_mps2 for s in s_pin])
    np.testing.assert_allclose(acc_pin[:, :2], acc_lin[:, :2],
                               atol=0.02 * np.max(np.abs(acc_lin[:, :2])))  # fmt: skip


# ------------------------------------------------------------------------ base and protocol


def test_base_follows_command_through_the_drive_limits():
    """The base reaches a feasible command; an infeasible one is scaled to the wheel limit."""
    plant = _plant()
    _run(plant, 1.0, cmd=(0.3, 0.2, 0.0))
    np.testing.assert_allclose(plant.state.velocity, [0.3, 0.2, 0.0], atol=1e-6)
    plant.reset(np.zeros(3))
    for _ in range(100):
        plant.step(np.array([5.0, 0.0, 3.0]), np.zeros(3), 0.02)
        state = plant.state
        assert np.max(np.abs(state.wheel_speeds_radps)) <= plant.drive.wheel_speed_limit_radps
        assert np.max(np.abs(state.wheel_accels_radps2)) <= (
            plant.drive.wheel_accel_limit_radps2 * (1 + 1e-9)
        )
    assert np.max(np.abs(plant.state.wheel_speeds_radps)) == pytest.approx(
        plant.drive.wheel_speed_limit_radps
    )


def test_protocol_reset_step_and_durations():
    """reset() puts the robot at rest at pose0; step() returns IMU samples at the IMU rate."""
    plant = _plant()
    state = plant.reset(np.array([1.0, 2.0, 0.5]))
    np.testing.assert_array_equal(state.pose, [1.0, 2.0, 0.5])
    assert state.t_s == 0.0 and not np.any(state.torso_rad)
    samples = plant.step(np.zeros(3), np.zeros(3), 0.02)
    assert [s.t_s for s in samples] == pytest.approx([0.005, 0.010, 0.015, 0.020])
    assert plant.state.t_s == pytest.approx(0.02)
    with pytest.raises(ValueError, match="multiple of the plant step"):
        plant.step(np.zeros(3), np.zeros(3), 0.0105)
    with pytest.raises(ValueError, match="finite"):
        plant.step(np.zeros(3), np.array([np.nan, 0.0, 0.0]), 0.02)


def test_integrators_agree():
    """Semi-implicit (Verlet) and RK4 give the same trajectory under a push while turning."""
    a, b = _plant(), _plant(integrator="rk4")
    _, angles_a, _ = _run(a, 1.0, cmd=(0.2, 0.1, 0.6), force=(30.0, -10.0, 2.0))
    _, angles_b, _ = _run(b, 1.0, cmd=(0.2, 0.1, 0.6), force=(30.0, -10.0, 2.0))
    np.testing.assert_allclose(angles_a, angles_b, atol=1e-4 * np.max(np.abs(angles_b)))
    np.testing.assert_allclose(a.state.pose, b.state.pose, atol=1e-12)


def test_copying_binding_fallback_matches_the_view_path():
    """Without views into Pinocchio's storage, the slower path gives identical accelerations."""
    fast, slow = DancerModel(URDF, PARAMS), DancerModel(URDF, PARAMS)
    assert fast._views_ok
    slow._views_ok = False
    args = ([0.1, -0.05, 0.2], [0.3, 0.1, -0.2], [0.2, 0.1, 0.5], [0.3, -0.1, 0.2])
    for force in ([20.0, 15.0, 2.0], [0.0, 0.0, 0.0], [-5.0, 0.0, 1.0]):
        fast.set_handle_force(force)
        slow.set_handle_force(force)
        assert fast.torso_acceleration_list(*args) == slow.torso_acceleration_list(*args)


def test_planar_joint_integration_matches_pinocchio():
    """The base pose follows pinocchio.integrate of the planar joint (x, y, cos, sin) exactly."""
    import pinocchio as pin

    plant = _plant()
    plant.reset(np.array([0.5, -0.3, 2.0]))
    _run(plant, 0.5, cmd=(0.2, 0.1, 1.0))
    model = plant.model.model
    q = plant.configuration()
    assert q[2] ** 2 + q[3] ** 2 == pytest.approx(1.0, abs=1e-15)
    plant.step(np.array([0.2, 0.1, 1.0]), np.zeros(3), 0.001)
    v = np.zeros(model.nv)
    v[:3] = rotation_world_to_body(plant.state.pose[2]) @ plant.state.velocity
    expected = pin.integrate(model, q, v * 1e-3)
    got = plant.configuration()
    np.testing.assert_allclose(got[:4], expected[:4], atol=1e-12)


def test_experiment_may_point_to_its_own_model_files(tmp_path):
    """Relative URDF/parameter paths resolve next to the experiment; the files' values are used."""
    from dancempc import config as cfg

    (tmp_path / "robot").mkdir()
    (tmp_path / "robot" / "mine.urdf").write_text(URDF.read_text())
    params = PARAMS.read_text().replace("stiffness_nm_per_rad: [600.0, 600.0, 80.0]",
                                        "stiffness_nm_per_rad: [900.0, 700.0, 50.0]")  # fmt: skip
    (tmp_path / "robot" / "mine.yaml").write_text(params)
    yaml_text = (
        "name: own_model\n"
        "reference: {routine: [{step: CCL}]}\n"
        "plant: {kind: pinocchio, pinocchio: {urdf: robot/mine.urdf, params: robot/mine.yaml}}\n"
    )
    (tmp_path / "exp.yaml").write_text(yaml_text)
    config = cfg.load(tmp_path / "exp.yaml")
    plant = PinocchioPlant(config, np.random.default_rng(0))
    np.testing.assert_array_equal(plant.torso_parameters().stiffness_nm_per_rad, [900, 700, 50])
    missing = config.with_updates({"plant.pinocchio.urdf": "robot/none.urdf"})
    with pytest.raises(ConfigError, match="plant.pinocchio.urdf"):
        PinocchioPlant(missing, np.random.default_rng(0))
    override = config.with_updates({"plant.pinocchio.damping_nms_per_rad": [1.0, 2.0, 3.0]})
    plant = PinocchioPlant(override, np.random.default_rng(0))
    np.testing.assert_array_equal(plant.torso_parameters().damping_nms_per_rad, [1, 2, 3])


def _substeps_counted(plant: PinocchioPlant) -> list[int]:
    count = [0]
    substep = plant._substep

    def counted(*args):
        count[0] += 1
        return substep(*args)

    plant._substep = counted
    return count


_SEGMENTS = {
    "still": ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    "negative zeros": ((-0.0, 0.0, -0.0), (0.0, -0.0, 0.0)),
    "driven": ((0.3, -0.1, 0.4), (0.0, 0.0, 0.0)),
    "pushed": ((0.0, 0.0, 0.0), (25.0, -5.0, 1.0)),
}


@settings(max_examples=12, deadline=None)
@given(
    segments=st.lists(
        st.tuples(st.sampled_from(sorted(_SEGMENTS)), st.integers(1, 6)), min_size=1, max_size=6
    ),
    tilt=st.booleans(),
)
def test_standing_still_skips_substeps_and_changes_no_bit(segments, tilt):
    """A plant that skips the substeps of a tick whose first substep changed no bit of the
    state (standing still, untouched) gives bit for bit the samples and states of one that runs
    every substep, on any sequence of still, driven and pushed ticks, from rest or from a
    tilted, swinging torso (not still: nothing may be skipped). With the calibration pre-roll
    first, ticks are skipped."""
    from dancempc.robot import pinocchio_plant

    imu = {"gyro_noise_radps": 0.01, "acc_noise_mps2": 0.05}
    fast, slow = _plant(imu=imu, seed=3), _plant(imu=imu, seed=3)
    for plant in (fast, slow):
        plant.reset(np.array([0.4, -0.2, 0.7]))
        if tilt:
            plant.set_torso_state(np.array([0.02, -0.03, 0.01]), np.array([0.1, 0.0, -0.2]))
    ran_fast, ran_slow = _substeps_counted(fast), _substeps_counted(slow)
    plan = [("still", 5), *segments]
    a = [(k, fast.step(np.array(c), np.array(f), 0.02)) for k, n in plan for c, f in
         [_SEGMENTS[k]] * n]  # fmt: skip
    with mock.patch.object(pinocchio_plant, "_same_bits", lambda x, y: False):
        b = [(k, slow.step(np.array(c), np.array(f), 0.02)) for k, n in plan for c, f in
             [_SEGMENTS[k]] * n]  # fmt: skip
    for (_, sa), (_, sb) in zip(a, b, strict=True):
        assert len(sa) == len(sb)
        for x, y in zip(sa, sb, strict=True):
            assert x.t_s == y.t_s
            assert x.gyro_radps.tobytes() == y.gyro_radps.tobytes()
            assert x.acc_mps2.tobytes() == y.acc_mps2.tobytes()
    for name in ("pose", "velocity", "accel", "torso_rad", "torso_rate_radps",
                 "wheel_speeds_radps", "wheel_accels_radps2"):  # fmt: skip
        assert getattr(fast.state, name).tobytes() == getattr(slow.state, name).tobytes(), name
    assert fast.t_s == slow.t_s and ran_slow[0] == 20 * len(a)
    if not tilt:  # the pre-roll from rest: after the first tick (which sets the motors' last
        # step length), one substep of each of its four other ticks ran
        assert ran_fast[0] <= ran_slow[0] - 4 * 19
