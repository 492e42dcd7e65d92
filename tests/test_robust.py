"""Tests of dancempc.robust and of both estimators on the real BROAD recordings (issue 7).

BROAD: D. Laidig, M. Caruso, A. Cereatti, T. Seel, "BROAD - A Benchmark for Robust Inertial
Orientation Estimation", Data 6(7):72, 2021, CC BY 4.0, https://github.com/dlaidig/broad.
The BROAD tests skip (with the reason) only where the data folder is absent.
"""

from __future__ import annotations

import math
import os
import time
from functools import cache

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dancempc.config import EstimatorConfig
from dancempc.estimate import broad_rmse_deg
from dancempc.estimation import AttitudeEstimator, EstimateFlag
from dancempc.logs import read_broad_reference, read_log
from dancempc.robust import RobustEstimator
from dancempc.types import ImuSample
from tests.conftest import missing_shared_data, shared_data

G_MPS2 = 9.81

TRIALS = {
    "02": "02_undisturbed_slow_rotation_B",
    "05": "05_undisturbed_slow_rotation_with_breaks_B",
    "07": "07_undisturbed_fast_rotation_B",
    "12": "12_undisturbed_slow_translation_C",
    "14": "14_undisturbed_slow_translation_with_breaks_B",
}

# The paper's per-axis filter tuned for BROAD's IMU (285.7 Hz, a hand-held sensor): slower
# accelerometer correction than on the robot, and the Euler-angle rates from the gyro, without
# which the yaw motion of the translation trials couples into roll and pitch (2.3-2.6 deg).
PAPER_BROAD = {"euler_rates": True, "q_angle": 3e-10, "q_gyro_bias": 3e-12, "r_angle": 1e-3}

# Inclination RMSE [deg] over movement samples of ahrs 0.4.0's Madgwick, Mahony and EKF in 6D
# mode with default parameters (frequency = the trial's rate), computed by
# ``benchmarks/estimate_broad.py`` (too slow for the test run: 2-10 k samples/s; re-checked by
# ``test_ahrs_reference_numbers`` with DANCEMPC_SLOW=1).
AHRS_RMSE_DEG = {
    "02": {"madgwick": 0.606, "mahony": 0.459, "ekf": 0.654},
    "05": {"madgwick": 0.549, "mahony": 0.528, "ekf": 0.540},
    "07": {"madgwick": 2.049, "mahony": 4.023, "ekf": 1.813},
    "12": {"madgwick": 1.332, "mahony": 1.812, "ekf": 1.308},
    "14": {"madgwick": 1.172, "mahony": 1.958, "ekf": 1.262},
}


BROAD = shared_data("imu/broad", f"{TRIALS['12']}.hdf5")
needs_broad = pytest.mark.skipif(BROAD is None, reason=missing_shared_data("imu/broad"))


@cache
def _trial(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    assert BROAD is not None
    path = BROAD / f"{TRIALS[name]}.hdf5"
    log = read_log(path)
    ref = read_broad_reference(path)
    return log.t_s, log.gyro_radps, log.acc_mps2, ref.quat_wxyz, ref.movement, ref.sampling_rate_hz


def _incl_rmse(angles: np.ndarray, quat: np.ndarray, movement: np.ndarray) -> float:
    return broad_rmse_deg(angles[:, 0], angles[:, 1], quat, movement)["inclination"]


@cache
def _robust_rmse(name: str) -> float:
    t, gyro, acc, quat, movement, rate = _trial(name)
    angles = RobustEstimator(EstimatorConfig(), 1.0 / rate).estimate(t, gyro, acc)
    return _incl_rmse(angles, quat, movement)


@cache
def _paper_rmse(name: str) -> float:
    t, gyro, acc, quat, movement, rate = _trial(name)
    angles = AttitudeEstimator(EstimatorConfig(**PAPER_BROAD), 1.0 / rate).estimate(t, gyro, acc)
    return _incl_rmse(angles, quat, movement)


# ------------------------------------------------------------------------- BROAD accuracy


@needs_broad
@pytest.mark.parametrize("name", ["12", "14"])
def test_paper_estimator_translation_trials(name: str) -> None:
    """The paper's filter has inclination RMSE <= 2.0 deg on the translation trials."""
    assert _paper_rmse(name) <= 2.0


@needs_broad
@pytest.mark.parametrize("name", ["12", "14"])
def test_robust_estimator_translation_trials(name: str) -> None:
    """The robust estimator has inclination RMSE <= 0.8 deg on the translation trials."""
    assert _robust_rmse(name) <= 0.8


@needs_broad
@pytest.mark.parametrize("name", ["02", "05", "07"])
def test_robust_estimator_rotation_trials(name: str) -> None:
    """The robust estimator has inclination RMSE <= 1.5 deg on the rotation trials."""
    assert _robust_rmse(name) <= 1.5


@needs_broad
@pytest.mark.parametrize("name", sorted(TRIALS))
def test_robust_at_least_as_accurate_as_best_ahrs_filter(name: str) -> None:
    """On every trial the robust estimator beats the best of ahrs' Madgwick/Mahony/EKF (6D)."""
    assert _robust_rmse(name) <= min(AHRS_RMSE_DEG[name].values())


@needs_broad
@pytest.mark.skipif(not os.environ.get("DANCEMPC_SLOW"), reason="slow (2 min): DANCEMPC_SLOW=1")
@pytest.mark.slow
def test_ahrs_reference_numbers() -> None:
    """The embedded ahrs numbers are what ahrs computes (to 0.005 deg)."""
    ahrs = pytest.importorskip("ahrs")
    for name, expected in AHRS_RMSE_DEG.items():
        t, gyro, acc, quat, movement, rate = _trial(name)
        for key, cls in (
            ("madgwick", ahrs.filters.Madgwick),
            ("mahony", ahrs.filters.Mahony),
            ("ekf", ahrs.filters.EKF),
        ):
            q = cls(gyr=gyro, acc=acc, frequency=rate).Q
            roll = np.arctan2(
                2 * (q[:, 0] * q[:, 1] + q[:, 2] * q[:, 3]), 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)
            )
            pitch = np.arcsin(np.clip(2 * (q[:, 0] * q[:, 2] - q[:, 3] * q[:, 1]), -1, 1))
            rmse = broad_rmse_deg(roll, pitch, quat, movement)["inclination"]
            assert rmse == pytest.approx(expected[key], abs=0.005), (name, key)


# ---------------------------------------------------------------------- faults on BROAD


def _faulty_runs(kind: str, name: str) -> dict[str, float]:
    t, gyro, acc, quat, movement, rate = _trial(name)
    cfg = EstimatorConfig() if kind == "robust" else EstimatorConfig(**PAPER_BROAD)

    def make() -> AttitudeEstimator | RobustEstimator:
        return (
            RobustEstimator(cfg, 1 / rate) if kind == "robust" else AttitudeEstimator(cfg, 1 / rate)
        )

    clean = make().estimate(t, gyro, acc)
    rng = np.random.default_rng(1)
    n = t.shape[0]
    bad = rng.random(n) < 0.05
    g_nan, a_nan = gyro.copy(), acc.copy()
    g_nan[bad] = np.nan
    a_nan[bad] = np.nan
    with_nan, flags = make().estimate_flagged(t, g_nan, a_nan)
    keep = np.sort(rng.permutation(n)[: int(0.9 * n)])
    t_jitter = t[keep] + rng.uniform(-0.2, 0.2, keep.size) / rate
    dropped = make().estimate(t_jitter, gyro[keep], acc[keep])
    # pointwise inclination difference to the clean run at the kept samples
    g_clean = _gravity(clean[keep])
    g_drop = _gravity(dropped)
    diff = np.degrees(np.arccos(np.clip(np.sum(g_clean * g_drop, axis=1), -1.0, 1.0)))
    return {
        "clean": _incl_rmse(clean, quat, movement),
        "nan": _incl_rmse(with_nan, quat, movement),
        "nan_finite": float(np.all(np.isfinite(with_nan))),
        "nan_flagged": float(np.all(flags[bad] & EstimateFlag.NAN)),
        "dropped": _incl_rmse(dropped, quat[keep], movement[keep]),
        "max_diff": float(diff[movement[keep]].max()),
    }


def _gravity(angles: np.ndarray) -> np.ndarray:
    """Unit 'up' in the body frame from roll and pitch."""
    roll, pitch = angles[:, 0], angles[:, 1]
    return np.stack(
        [-np.sin(pitch), np.sin(roll) * np.cos(pitch), np.cos(roll) * np.cos(pitch)], axis=1
    )


@needs_broad
@pytest.mark.parametrize(("kind", "name"), [("robust", "12"), ("robust", "02"), ("paper", "12")])
def test_nan_drop_and_jitter_robustness(kind: str, name: str) -> None:
    """5% NaN: RMSE +<= 0.5 deg, finite; 10% dropped + 20% jitter: within 1 deg of clean."""
    r = _faulty_runs(kind, name)
    assert r["nan_finite"] == 1.0 and r["nan_flagged"] == 1.0
    assert r["nan"] - r["clean"] <= 0.5
    assert abs(r["dropped"] - r["clean"]) <= 1.0
    if name == "12":  # a slow trial: the whole run stays within 1 deg of the clean one
        assert r["max_diff"] <= 1.0


@needs_broad
def test_robust_batch_throughput() -> None:
    """Batch mode on trial 12 runs at >= 300,000 samples/s (CPU time, median of 5)."""
    t, gyro, acc, _, _, rate = _trial("12")
    est = RobustEstimator(EstimatorConfig(), 1.0 / rate)
    times = []
    for _ in range(5):
        est.reset()
        start = time.process_time()
        est.estimate(t, gyro, acc)
        times.append(time.process_time() - start)
    assert t.shape[0] / float(np.median(times)) >= 300_000


@needs_broad
def test_streaming_equals_batch_on_real_data_with_faults() -> None:
    """update() sample by sample equals estimate() (1e-10 rad) on fast rotation with faults."""
    t, gyro, acc, _, _, rate = _trial("07")
    start = int(30 * rate)
    sl = slice(start, start + 3000)
    t, gyro, acc = t[sl].copy(), gyro[sl].copy(), acc[sl].copy()
    rng = np.random.default_rng(0)
    gyro[rng.random(3000) < 0.03] = np.nan
    acc[100, 2] = np.inf
    t[500] = t[499]
    t[1500:] += 0.05  # a gap of about 14 samples
    acc[2000, 0] = 400.0  # saturated
    batch = RobustEstimator(EstimatorConfig(), 1.0 / rate)
    out_b, flags_b = batch.estimate_flagged(t, gyro, acc)
    stream = RobustEstimator(EstimatorConfig(), 1.0 / rate)
    out_s = np.empty_like(out_b)
    flags_s = np.empty(3000, dtype=np.int64)
    for k in range(3000):
        out_s[k] = stream.update(ImuSample(t[k], gyro[k], acc[k]))
        flags_s[k] = stream.last_flags
    np.testing.assert_allclose(out_s, out_b, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(flags_s, flags_b)
    assert flags_b[500] & EstimateFlag.DROPPED and flags_b[1500] & EstimateFlag.DROPPED
    assert flags_b[2000] & EstimateFlag.SATURATED and flags_b[100] & EstimateFlag.NAN
    # and in two batches of arbitrary length
    split = RobustEstimator(EstimatorConfig(), 1.0 / rate)
    out_2 = np.vstack(
        [
            split.estimate(t[:777], gyro[:777], acc[:777]),
            split.estimate(t[777:], gyro[777:], acc[777:]),
        ]
    )
    np.testing.assert_allclose(out_2, out_b, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------- synthetic motion


def _synthetic(
    seconds: float, seed: int, dt: float = 0.005, linear: float = 1.0, tumble: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Rotation]:
    """A wobbling (or tumbling) IMU with noise, constant bias and linear acceleration."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds / dt))
    t = np.arange(n) * dt
    if tumble:
        rotvec = np.stack([1.1 * t, 0.7 * np.sin(0.3 * t) * t, 0.4 * t], axis=1)
        rot = Rotation.from_rotvec(rotvec)
    else:
        roll = 0.3 * np.sin(2 * np.pi * 0.1 * t)
        pitch = 0.3 * np.sin(2 * np.pi * 0.13 * t + 1.0)
        yaw = 1.5 * np.sin(2 * np.pi * 0.05 * t)
        rot = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1))
    rate = (rot[:-1].inv() * rot[1:]).as_rotvec() / dt  # mean body rate over each interval
    gyro = np.vstack([rate[:1], rate])
    a_lin = linear * np.stack(
        [
            np.sin(2 * np.pi * 0.7 * t),
            np.cos(2 * np.pi * 0.53 * t),
            0.5 * np.sin(2 * np.pi * 0.31 * t),
        ],
        axis=1,
    )
    acc = rot.inv().apply(np.array([0.0, 0.0, G_MPS2]) + a_lin)
    gyro = gyro + np.array([0.003, -0.002, 0.001]) + 0.002 * rng.standard_normal((n, 3))
    acc = acc + 0.02 * rng.standard_normal((n, 3))
    return t, gyro, acc, rot


def _tilt_error_deg(angles: np.ndarray, rot: Rotation) -> np.ndarray:
    up_true = rot.inv().apply([0.0, 0.0, 1.0])
    cos = np.clip(np.sum(_gravity(angles) * up_true, axis=1), -1.0, 1.0)
    return np.degrees(np.arccos(cos))


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_bias_step_absorbed_within_10_s(axis: int) -> None:
    """A 0.5 deg/s gyro bias step leaves < 1 deg tilt error from 10 s after the step on."""
    t, gyro, acc, rot = _synthetic(100.0, seed=4)
    gyro[t >= 50.0, axis] += math.radians(0.5)
    angles = RobustEstimator(EstimatorConfig(), 0.005).estimate(t, gyro, acc)
    err = _tilt_error_deg(angles, rot)
    assert err[t >= 60.0].max() < 1.0


def test_correct_at_any_attitude_where_the_paper_filter_is_not() -> None:
    """Tumbling through every attitude: robust tilt error < 1.5 deg; the per-axis filter fails."""
    t, gyro, acc, rot = _synthetic(60.0, seed=5, linear=0.3, tumble=True)
    robust = RobustEstimator(EstimatorConfig(), 0.005).estimate(t, gyro, acc)
    paper = AttitudeEstimator(EstimatorConfig(), 0.005).estimate(t, gyro, acc)
    settled = t >= 10.0
    assert _tilt_error_deg(robust, rot)[settled].max() < 1.5
    assert _tilt_error_deg(paper, rot)[settled].max() > 10.0


@pytest.mark.parametrize("up", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0.3, -0.8, 0.5)])
def test_static_attitudes_including_upside_down(up: tuple[float, float, float]) -> None:
    """At rest in any orientation the estimate converges to the true gravity direction."""
    up_body = np.asarray(up, dtype=float) / np.linalg.norm(up)
    n = 4000
    rng = np.random.default_rng(0)
    acc = G_MPS2 * up_body + 0.02 * rng.standard_normal((n, 3))
    gyro = np.array([0.003, -0.002, 0.001]) + 0.002 * rng.standard_normal((n, 3))
    est = RobustEstimator(EstimatorConfig(), 0.005)
    est.estimate(np.arange(n) * 0.005, gyro, acc)
    assert np.degrees(np.arccos(np.clip(est.gravity_body @ up_body, -1, 1))) < 0.2
    np.testing.assert_allclose(est.bias_radps, [0.003, -0.002, 0.001], atol=5e-4)


def test_gates_reduce_the_error_of_a_sustained_acceleration() -> None:
    """A 1.5 s, 8 m/s^2 push: the adaptive weight and gate cut the peak tilt error by > 30%."""
    dt = 0.005
    n = int(40 / dt)
    t = np.arange(n) * dt
    acc = np.tile([0.0, 0.0, G_MPS2], (n, 1))
    push = (t >= 20.0) & (t < 21.5)
    acc[push, 0] += 8.0
    gyro = np.zeros((n, 3))
    gated = RobustEstimator(EstimatorConfig(), dt).estimate(t, gyro, acc)
    open_cfg = EstimatorConfig(robust_gate_acc_norm_mps2=1e6, robust_gate_innovation_rad=math.pi)
    ungated = RobustEstimator(open_cfg, dt).estimate(t, gyro, acc)
    peak_gated = np.degrees(np.abs(gated[:, 1])).max()
    peak_open = np.degrees(np.abs(ungated[:, 1])).max()
    assert peak_gated < 0.7 * peak_open


def test_self_motion_compensation_removes_known_base_acceleration() -> None:
    """With compensation, a known base acceleration does not tilt the estimate (< 0.05 deg)."""
    dt = 0.005
    n = int(30 / dt)
    t = np.arange(n) * dt
    base = np.zeros((n, 3))
    base[(t >= 10.0) & (t < 14.0), 0] = 1.0
    acc = np.array([0.0, 0.0, G_MPS2]) + base
    gyro = np.zeros((n, 3))
    on = RobustEstimator(EstimatorConfig(self_motion_compensation=True), dt)
    off = RobustEstimator(EstimatorConfig(self_motion_compensation=False), dt)
    a_on = on.estimate(t, gyro, acc, base_accel_body_mps2=base)
    a_off = off.estimate(t, gyro, acc, base_accel_body_mps2=base)
    assert np.degrees(np.abs(a_on[:, :2])).max() < 0.05
    assert np.degrees(np.abs(a_off[:, 1])).max() > 0.5
    # the streaming path reads the sample's field
    stream = RobustEstimator(EstimatorConfig(self_motion_compensation=True), dt)
    last = [stream.update(ImuSample(t[k], gyro[k], acc[k], 0.0, base[k])) for k in range(n)]
    np.testing.assert_allclose(np.array(last), a_on, atol=1e-10)


def test_twist_channel_matches_the_paper_estimator() -> None:
    """Twist is the same leaky integral of gyro z minus the base yaw rate in both estimators."""
    dt = 0.005
    n = 2000
    t = np.arange(n) * dt
    rng = np.random.default_rng(3)
    gyro = np.zeros((n, 3))
    gyro[:, 2] = 0.2 * np.sin(t)
    yaw = 0.05 * rng.standard_normal(n)
    acc = np.tile([0.0, 0.0, G_MPS2], (n, 1))
    robust = RobustEstimator(EstimatorConfig(), dt).estimate(t, gyro, acc, yaw)
    paper = AttitudeEstimator(EstimatorConfig(), dt).estimate(t, gyro, acc, yaw)
    np.testing.assert_allclose(robust[:, 2], paper[:, 2], atol=1e-12)


def test_non_finite_state_is_reset_and_flagged() -> None:
    """A non-finite state is reset at the next block end and flagged RESET."""
    est = RobustEstimator(EstimatorConfig(robust_block_s=0.05), 0.005)
    n = 40
    t = np.arange(n) * 0.005
    est.estimate(t[:5], np.zeros((5, 3)), np.tile([0, 0, G_MPS2], (5, 1)))
    est._y1[:] = np.nan  # simulate a numerical breakdown
    assert not est.healthy
    _, flags = est.estimate_flagged(
        t[5:], np.zeros((n - 5, 3)), np.tile([0, 0, G_MPS2], (n - 5, 1))
    )
    assert np.any(flags & EstimateFlag.RESET)
    assert est.healthy


def test_complex_pair_scan_equals_sequential_quaternion_products() -> None:
    """The prefix-scan of quaternions as complex pairs equals sequential Hamilton products."""
    from dancempc.robust import _scan_complex, quaternion_multiply

    rng = np.random.default_rng(2)
    q = rng.standard_normal((37, 4))
    q /= np.linalg.norm(q, axis=1)[:, None]
    z1 = q[:, 0] + 1j * q[:, 1]
    z2 = q[:, 2] + 1j * q[:, 3]
    _scan_complex(z1, z2)
    expected = q.copy()
    for k in range(1, 37):
        expected[k] = quaternion_multiply(expected[k - 1], q[k])
    got = np.stack([z1.real, z1.imag, z2.real, z2.imag], axis=1)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-14)
