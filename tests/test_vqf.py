"""estimator.kind vqf: agreement with the vqf package, streaming = batch, flags, bad samples."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import vqf
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc.config import EstimatorConfig, VqfConfig
from dancempc.estimate import make_estimator, run_estimate
from dancempc.estimation import EstimateFlag
from dancempc.logs import read_broad_reference, read_log
from dancempc.types import ImuSample
from dancempc.vqf_estimator import VqfEstimator, euler_from_quaternion

DT = 0.005
HEADER = "t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z"


def _broad(name: str) -> Path | None:
    from tests.conftest import shared_data_candidates

    for folder in (base / "imu" / "broad" for base in shared_data_candidates()):
        if (folder / name).is_file():
            return folder / name
    return None


def _motion(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A torso-like motion: smooth tilts, a gyro bias, noise; specific force consistent."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    roll = 0.1 * np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 6))
    pitch = 0.15 * np.sin(2 * np.pi * 0.2 * t + rng.uniform(0, 6))
    droll = np.gradient(roll, DT)
    dpitch = np.gradient(pitch, DT)
    gyro = np.column_stack([droll, dpitch, 0.05 * np.sin(t)])
    gyro += np.array([0.004, -0.003, 0.002]) + 0.003 * rng.standard_normal((n, 3))
    g = 9.81
    acc = np.column_stack(
        [-g * np.sin(pitch), g * np.cos(pitch) * np.sin(roll), g * np.cos(pitch) * np.cos(roll)]
    )
    acc += 0.05 * rng.standard_normal((n, 3))
    return t, gyro, acc


# ------------------------------------------------------------------ agreement with vqf itself


def test_defaults_are_vqfs_own() -> None:
    """Every estimator.vqf key maps to a VQF parameter with VQF's own default."""
    defaults = vqf.VQF(DT).params
    mine = VqfConfig().vqf_kwargs()
    assert set(mine) <= set(defaults)
    for key, value in mine.items():
        assert defaults[key] == pytest.approx(value, rel=1e-12), key


@pytest.mark.parametrize(
    "overrides", [{}, {"tau_acc_s": 1.0, "rest_th_gyr_degps": 1.0, "bias_clip_degps": 1.0}]
)
def test_agrees_with_the_vqf_package(overrides: dict[str, float]) -> None:
    """Same input: roll and pitch equal VQF run directly within 0.01 deg (here: bit-identical)."""
    t, gyro, acc = _motion(4000, seed=3)
    cfg = EstimatorConfig(vqf=VqfConfig(**overrides))
    ours = VqfEstimator(cfg, DT).estimate(t, gyro, acc)
    ref = vqf.VQF(DT, **cfg.vqf.vqf_kwargs()).updateBatch(
        np.ascontiguousarray(gyro), np.ascontiguousarray(acc)
    )
    roll, pitch, _ = euler_from_quaternion(ref["quat6D"])
    assert np.degrees(np.max(np.abs(ours[:, 0] - roll))) <= 0.01
    assert np.degrees(np.max(np.abs(ours[:, 1] - pitch))) <= 0.01


def test_agrees_with_the_vqf_package_on_broad() -> None:
    """On a real recording (BROAD trial 14) through dancempc estimate's path: <= 0.01 deg."""
    path = _broad("14_undisturbed_slow_translation_with_breaks_B.hdf5")
    if path is None:
        pytest.skip("BROAD data not available")
    log = read_log(path)
    dt = 1.0 / read_broad_reference(path).sampling_rate_hz
    ours = VqfEstimator(EstimatorConfig(), dt).estimate(log.t_s, log.gyro_radps, log.acc_mps2)
    ref = vqf.VQF(dt).updateBatch(
        np.ascontiguousarray(log.gyro_radps), np.ascontiguousarray(log.acc_mps2)
    )
    roll, pitch, _ = euler_from_quaternion(ref["quat6D"])
    assert np.degrees(np.max(np.abs(ours[:, 0] - roll))) <= 0.01
    assert np.degrees(np.max(np.abs(ours[:, 1] - pitch))) <= 0.01


def test_euler_from_quaternion_inverts_the_zyx_rotation() -> None:
    """Z-Y'-X'' angles from the quaternion of R = Rz Ry Rx give back the angles (1e-12 rad)."""
    from dancempc.estimate import quaternion_from_euler

    rng = np.random.default_rng(0)
    roll = rng.uniform(-3, 3, 200)
    pitch = rng.uniform(-1.5, 1.5, 200)
    yaw = rng.uniform(-3, 3, 200)
    r, p, y = euler_from_quaternion(quaternion_from_euler(roll, pitch, yaw))
    np.testing.assert_allclose(
        np.column_stack([r, p, y]), np.column_stack([roll, pitch, yaw]), atol=1e-9
    )


# --------------------------------------------------------------------- streaming == batch


@settings(max_examples=25, deadline=None)
@given(
    cuts=st.lists(st.integers(0, 1500), max_size=4),
    bad=st.lists(
        st.tuples(
            st.integers(0, 1499), st.sampled_from(["nan", "spike", "huge", "sat", "dup", "gap"])
        ),
        max_size=6,
    ),
    kind=st.sampled_from(["vqf", "paper"]),
)
def test_stream_equals_batch_in_any_chunks(
    cuts: list[int], bad: list[tuple[int, str]], kind: str
) -> None:
    """Whatever the chunking and the bad samples: batch chunks == sample by sample (1e-12 rad)."""
    t, gyro, acc = _motion(1500, seed=1)
    for i, what in bad:
        if what == "nan":
            gyro[i, 1] = np.nan
        elif what == "spike":
            gyro[i, 2] = 1e6
        elif what == "huge":
            acc[i] = 1e308
        elif what == "sat":
            acc[i, 0] = 200.0
        elif what == "dup" and i:
            t[i] = t[i - 1]
        elif what == "gap":
            t[i:] += 0.02
    cfg = EstimatorConfig()
    one = make_estimator(kind, cfg, DT)
    stream = np.array([one.update(ImuSample(t[k], gyro[k], acc[k])) for k in range(t.shape[0])])
    chunked = make_estimator(kind, cfg, DT)
    edges = [0, *sorted(cuts), t.shape[0]]
    parts = [
        chunked.estimate_flagged(t[a:b], gyro[a:b], acc[a:b])[0]
        for a, b in zip(edges, edges[1:], strict=False)
    ]
    np.testing.assert_allclose(np.concatenate(parts), stream, atol=1e-12, rtol=0)
    assert np.all(np.isfinite(stream))


# ------------------------------------------------------------------------------ bad samples


@pytest.mark.parametrize("kind", ["vqf", "paper"])
@pytest.mark.parametrize(
    "corrupt",
    [
        ("gyro spike 1e6 rad/s", lambda g, a: g.__setitem__((400, 2), 1e6)),
        ("gyro 1e308", lambda g, a: g.__setitem__(400, 1e308)),
        ("acc 1e308", lambda g, a: a.__setitem__(400, 1e308)),
        ("all 1e308", lambda g, a: (g.__setitem__(400, 1e308), a.__setitem__(400, -1e308))),
        ("gyro inf", lambda g, a: g.__setitem__((400, 0), np.inf)),
    ],
    ids=lambda c: c[0] if isinstance(c, tuple) else c,
)
def test_bad_sample_is_flagged_rejected_and_the_estimate_recovers(kind: str, corrupt) -> None:
    """A single impossible sample is flagged, not used; the estimate stays finite, within
    1e-3 rad of the clean run at once and within 1e-4 rad one second later."""
    t, gyro, acc = _motion(1200, seed=5)
    clean = make_estimator(kind, EstimatorConfig(), DT).estimate_flagged(t, gyro, acc)
    g, a = gyro.copy(), acc.copy()
    corrupt[1](g, a)
    angles, flags = make_estimator(kind, EstimatorConfig(), DT).estimate_flagged(t, g, a)
    assert np.all(np.isfinite(angles))
    assert flags[400] & (EstimateFlag.REJECTED | EstimateFlag.NAN)
    assert np.count_nonzero(flags) == 1
    err = np.abs(angles - clean[0])
    assert err.max() < 1e-3
    assert err[600:].max() < 1e-4


def test_saturated_axis_is_flagged_and_skips_the_accelerometer() -> None:
    """At or beyond the saturation threshold (but possible): SATURATED, the gyro still used."""
    t, gyro, acc = _motion(600, seed=2)
    cfg = EstimatorConfig()
    acc[100, 2] = cfg.saturation_acc_mps2
    gyro[200, 0] = cfg.saturation_gyro_radps * 1.5
    _, flags = VqfEstimator(cfg, DT).estimate_flagged(t, gyro, acc)
    assert flags[100] == EstimateFlag.SATURATED and flags[200] == EstimateFlag.SATURATED
    gyro[300, 0] = cfg.saturation_gyro_radps * cfg.reject_factor * 1.01
    _, flags = VqfEstimator(cfg, DT).estimate_flagged(t, gyro, acc)
    assert flags[300] == EstimateFlag.REJECTED


def test_timestamps_flagged_like_the_paper_filter() -> None:
    """dt <= 0 skipped, a long gap not integrated, lost samples flagged: DROPPED, as paper."""
    t, gyro, acc = _motion(800, seed=4)
    t[100] = t[99]  # repeated
    t[300:] += 0.5  # long gap (> 5 periods)
    t[500:] += 0.01  # two lost samples
    v = VqfEstimator(EstimatorConfig(), DT).estimate_flagged(t, gyro, acc)[1]
    p = make_estimator("paper", EstimatorConfig(), DT).estimate_flagged(t, gyro, acc)[1]
    np.testing.assert_array_equal(v, p)
    # 101: its interval from the last accepted stamp (99) is two periods
    assert v[100] == v[101] == v[300] == v[500] == EstimateFlag.DROPPED
    assert np.count_nonzero(v) == 4


def test_nan_time_and_values_keep_the_state_finite() -> None:
    """NaN timestamps, NaN bursts and inf everywhere: output finite, healthy after."""
    t, gyro, acc = _motion(1000, seed=6)
    t[10] = np.nan
    gyro[200:260] = np.nan
    acc[400:410] = np.inf
    est = VqfEstimator(EstimatorConfig(), DT)
    angles, flags = est.estimate_flagged(t, gyro, acc)
    assert np.all(np.isfinite(angles)) and est.healthy
    assert flags[10] == EstimateFlag.DROPPED
    assert np.all(flags[200:260] & EstimateFlag.NAN)


@pytest.mark.parametrize("kind", ["vqf", "paper"])
def test_estimate_command_survives_bad_samples(tmp_path: Path, kind: str) -> None:
    """A log with 1e6 rad/s and 1e308 samples: CSV and figure written, angles finite."""
    t, gyro, acc = _motion(2000, seed=7)
    gyro[500, 2] = 1e6
    gyro[900] = 1e308
    acc[1300] = -1e308
    log = tmp_path / "bad.csv"
    np.savetxt(log, np.column_stack([t, gyro, acc]), delimiter=",", header=HEADER, comments="")
    res = run_estimate(log, kind, out_path=tmp_path / "a.csv", dt_s=DT)
    data = np.loadtxt(res.out_path, delimiter=",", skiprows=1)
    assert np.all(np.isfinite(data))
    assert res.flag_counts["REJECTED"] == 3
    assert res.figure_path is not None and res.figure_path.stat().st_size > 1000
    assert np.max(np.abs(data[:, 1:3])) < 0.5


def test_vqf_is_the_default_of_estimate(tmp_path: Path) -> None:
    """No --estimator and no kind in the config: vqf; a config that sets kind: paper wins."""
    t, gyro, acc = _motion(300)
    log = tmp_path / "l.csv"
    np.savetxt(log, np.column_stack([t, gyro, acc]), delimiter=",", header=HEADER, comments="")
    assert run_estimate(log, figure=False, out_path=tmp_path / "a.csv").estimator == "vqf"
    cfg = tmp_path / "c.yaml"
    cfg.write_text("estimator:\n  kind: paper\n")
    res = run_estimate(log, config_path=cfg, figure=False, out_path=tmp_path / "b.csv")
    assert res.estimator == "paper"


def test_self_motion_compensation_removes_a_known_base_acceleration() -> None:
    """The base's known acceleration subtracted: a still, upright torso on an accelerating base
    reads upright (< 1e-3 rad); without compensation it tilts by about atan(a / g)."""
    n = 2000
    t = np.arange(n) * DT
    base = np.column_stack([np.full(n, 1.0), np.zeros(n), np.zeros(n)])  # 1 m/s^2 forward
    acc = np.array([0.0, 0.0, 9.81]) + base
    gyro = np.zeros((n, 3))
    on = VqfEstimator(EstimatorConfig(), DT).estimate_flagged(t, gyro, acc, None, base)[0]
    off = VqfEstimator(EstimatorConfig(self_motion_compensation=False), DT).estimate_flagged(
        t, gyro, acc, None, base
    )[0]
    assert np.max(np.abs(on[:, :2])) < 1e-3
    assert abs(off[-1, 1] + math.atan(1.0 / 9.81)) < 0.01


@pytest.mark.parametrize(
    ("kind", "extra"), [("paper", {}), ("paper", {"euler_rates": True}), ("vqf", {})]
)
@pytest.mark.parametrize("t0", [1.7e9, 1.7e9 + 0.123, 12345.678])
def test_estimates_do_not_depend_on_where_the_clock_starts(kind, extra, t0) -> None:
    """Time-shift invariance (audit lead 4): the same samples stamped from a UNIX time (1.7e9 s,
    where a 5 ms period carries 2e-7 s of rounding) give the same angles within 1e-6 rad and the
    same flags as stamped from 0, gaps and a backwards stamp included. Measured: 4e-8 rad on
    roll/pitch, 1.2e-7 rad on the twist over 100 s (refuted: VQF's nominal period is not used
    where the stamps' rounding matters)."""
    t, gyro, acc = _motion(20000, seed=1)
    gyro[:, 2] += 0.5 * np.sin(2 * np.pi * 0.5 * t)  # a twist to integrate
    keep = np.ones(t.size, dtype=bool)
    keep[[500, 501, 502, 7000, 7001]] = False  # two gaps: DROPPED, rate held
    t, gyro, acc = t[keep], gyro[keep], acc[keep]
    t[9000] = t[8999]  # a repeated stamp: skipped
    cfg = EstimatorConfig(kind=kind, **extra)
    base, base_flags = make_estimator(kind, cfg, DT).estimate_flagged(t, gyro, acc)
    shifted, flags = make_estimator(kind, cfg, DT).estimate_flagged(t0 + t, gyro, acc)
    np.testing.assert_array_equal(flags, base_flags)
    assert np.any(base_flags & int(EstimateFlag.DROPPED))
    np.testing.assert_allclose(shifted, base, rtol=0.0, atol=1e-6)
