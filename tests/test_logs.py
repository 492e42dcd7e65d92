"""Tests of dancempc.logs (CSV / BROAD readers) and dancempc.estimate (command, BROAD metric)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import cli
from dancempc.config import EstimatorConfig
from dancempc.errors import ConfigError, LogFormatError
from dancempc.estimate import (
    broad_errors_deg,
    load_estimator_config,
    make_estimator,
    quaternion_from_euler,
    run_estimate,
)
from dancempc.logs import CsvColumns, open_log, read_broad_reference, read_log
from tests.conftest import missing_shared_data, shared_data

HEADER = "t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z"


BROAD = shared_data("imu/broad", "12_undisturbed_slow_translation_C.hdf5")
needs_broad = pytest.mark.skipif(BROAD is None, reason=missing_shared_data("imu/broad"))


def _samples(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.005
    gyro = 0.2 * rng.standard_normal((n, 3))
    acc = np.array([0.0, 0.0, 9.81]) + 0.5 * rng.standard_normal((n, 3))
    return t, gyro, acc


def _write_csv(path: Path, t: np.ndarray, gyro: np.ndarray, acc: np.ndarray) -> Path:
    table = np.column_stack([t, gyro, acc])
    np.savetxt(path, table, delimiter=",", header=HEADER, comments="", fmt="%.17g")
    return path


# ------------------------------------------------------------------------------------ CSV


def test_csv_round_trip_in_chunks(tmp_path: Path) -> None:
    """A CSV log streams back exactly, in chunks no larger than requested."""
    t, gyro, acc = _samples(1000)
    log = open_log(_write_csv(tmp_path / "log.csv", t, gyro, acc))
    chunks = list(log.chunks(300))
    assert [len(c) for c in chunks] == [300, 300, 300, 100]
    assert [c.start for c in chunks] == [0, 300, 600, 900]
    np.testing.assert_array_equal(np.concatenate([c.t_s for c in chunks]), t)
    np.testing.assert_array_equal(np.concatenate([c.gyro_radps for c in chunks]), gyro)
    np.testing.assert_array_equal(np.concatenate([c.acc_mps2 for c in chunks]), acc)
    assert log.nominal_period_s() == pytest.approx(0.005, rel=1e-9)


def test_csv_column_map_units_and_extra_columns(tmp_path: Path) -> None:
    """Renamed, reordered columns in ms, deg/s and g are read into s, rad/s and m/s^2."""
    t, gyro, acc = _samples(50)
    path = tmp_path / "log.csv"
    with path.open("w") as f:
        f.write("note,az,ay,ax,time_ms,gz,gy,gx,temp\n")
        for k in range(50):
            g = [float(v) for v in np.degrees(gyro[k])]
            a = [float(v) for v in acc[k] / 9.80665]
            ms = float(t[k] * 1e3)
            f.write(f"x,{a[2]!r},{a[1]!r},{a[0]!r},{ms!r},{g[2]!r},{g[1]!r},{g[0]!r},21.5\n")
    columns = CsvColumns(
        t="time_ms",
        gyro=("gx", "gy", "gz"),
        acc=("ax", "ay", "az"),
        time_unit="ms",
        gyro_unit="deg/s",
        acc_unit="g",
    )
    chunk = read_log(path, columns)
    np.testing.assert_allclose(chunk.t_s, t, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(chunk.gyro_radps, gyro, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(chunk.acc_mps2, acc, rtol=1e-12, atol=1e-15)


def test_csv_nan_values_pass_through(tmp_path: Path) -> None:
    """'nan' values are read as NaN (the estimators flag them); gz files are read too."""
    import gzip

    path = tmp_path / "log.csv.gz"
    with gzip.open(path, "wt") as f:
        f.write(HEADER + "\n0,0,0,0,0,0,9.8\n0.005,nan,0,0,0,0,9.8\n0.01,0,0,0,0,0,nan\n")
    chunk = read_log(path)
    assert np.isnan(chunk.gyro_radps[1, 0]) and np.isnan(chunk.acc_mps2[2, 2])
    assert len(chunk) == 3


@pytest.mark.parametrize(
    ("body", "line", "words"),
    [
        ("0,0,0,0,0,0,9.8\n0.01,0,0,0,0,0,9.8\n0.005,0,0,0,0,0,9.8\n", 4, "not monotonic"),
        ("0,0,0,0,0,0,9.8\n0.01,0,0,0,0,9.8\n", 3, "fields"),
        ("0,0,0,0,0,0,9.8\n0.01,0,abc,0,0,0,9.8\n", 3, "'abc' is not a number"),
        ("0,0,0,0,0,0,9.8\nnan,0,0,0,0,0,9.8\n", 3, "not finite"),
    ],
)
def test_csv_malformed_rows_name_the_line(tmp_path: Path, body: str, line: int, words: str) -> None:
    """A malformed row or a timestamp going backwards raises LogFormatError naming the line."""
    path = tmp_path / "bad.csv"
    path.write_text(HEADER + "\n" + body)
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    assert info.value.line == line
    assert words in str(info.value)
    assert f"line {line}" in str(info.value)


def test_csv_non_monotonic_across_chunks(tmp_path: Path) -> None:
    """Monotonicity is checked across chunk boundaries, with the right line number."""
    t, gyro, acc = _samples(200)
    t[150] = t[149] - 1e-3
    path = _write_csv(tmp_path / "log.csv", t, gyro, acc)
    with pytest.raises(LogFormatError) as info:
        list(open_log(path).chunks(50))
    assert info.value.line == 152  # header is line 1, sample k is line k + 2


def test_csv_header_problems(tmp_path: Path) -> None:
    """An empty file or a missing column is rejected at line 1, naming the column."""
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(LogFormatError, match="line 1"):
        open_log(empty)
    missing = tmp_path / "missing.csv"
    missing.write_text("t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y\n0,0,0,0,0,0\n")
    with pytest.raises(LogFormatError, match="acc_z"):
        open_log(missing)
    with pytest.raises(LogFormatError, match="no such file"):
        open_log(tmp_path / "nope.csv")


# ---------------------------------------------------------------------------------- BROAD


@needs_broad
def test_broad_hdf5_streams_like_the_whole_file_and_matches_the_csv() -> None:
    """BROAD HDF5 chunks equal a full read; t = k / rate; the derived CSV holds the same data."""
    import h5py

    assert BROAD is not None
    path = BROAD / "12_undisturbed_slow_translation_C.hdf5"
    log = open_log(path)
    assert log.format == "broad" and log.n_samples == 56121
    assert log.sampling_rate_hz == pytest.approx(285.714285714, rel=1e-9)
    chunks = list(log.chunks(20000))
    assert [len(c) for c in chunks] == [20000, 20000, 16121]
    with h5py.File(path) as f:
        gyr = f["imu_gyr"][:]
    np.testing.assert_array_equal(np.concatenate([c.gyro_radps for c in chunks]), gyr)
    np.testing.assert_allclose(chunks[1].t_s[0], 20000 / log.sampling_rate_hz, rtol=1e-15)
    csv = next(open_log(BROAD / "derived/12_undisturbed_slow_translation_C.csv.gz").chunks(5000))
    np.testing.assert_allclose(csv.gyro_radps, gyr[:5000], rtol=1e-9, atol=1e-12)
    ref = read_broad_reference(path)
    assert ref.quat_wxyz.shape == (56121, 4) and ref.movement.sum() == 36809


def test_hdf5_without_imu_datasets_is_rejected(tmp_path: Path) -> None:
    """An HDF5 file without imu_gyr/imu_acc raises LogFormatError."""
    import h5py

    path = tmp_path / "x.hdf5"
    with h5py.File(path, "w") as f:
        f["other"] = np.zeros(3)
    with pytest.raises(LogFormatError, match="imu_gyr"):
        open_log(path)


# ------------------------------------------------------------------------- BROAD metric


def test_broad_error_definitions() -> None:
    """Heading-only errors have zero inclination error; tilt errors are the tilt angle."""
    n = 5
    ref = quaternion_from_euler(np.zeros(n), np.full(n, 0.2), np.linspace(0, 2, n))
    est_heading = quaternion_from_euler(np.zeros(n), np.full(n, 0.2), np.linspace(0, 2, n) + 0.3)
    e = broad_errors_deg(est_heading, ref)
    np.testing.assert_allclose(e["inclination"], 0.0, atol=1e-6)
    np.testing.assert_allclose(e["heading"], math.degrees(0.3), atol=1e-9)
    np.testing.assert_allclose(e["total"], math.degrees(0.3), atol=1e-9)
    tilted = quaternion_from_euler(np.full(n, 0.1), np.zeros(n))
    e = broad_errors_deg(tilted, quaternion_from_euler(np.zeros(n), np.zeros(n)))
    np.testing.assert_allclose(e["inclination"], math.degrees(0.1), atol=1e-9)


# ------------------------------------------------------------------------------- estimate


@pytest.mark.parametrize("kind", ["paper", "vqf"])
def test_run_estimate_streams_identically_to_a_batch(tmp_path: Path, kind: str) -> None:
    """The written angles equal one batch estimate, whatever the chunk size (1e-8 rad, CSV %.9g)."""
    t, gyro, acc = _samples(3000, seed=2)
    gyro[700] = np.nan
    log = _write_csv(tmp_path / "log.csv", t, gyro, acc)
    result = run_estimate(log, kind, out_path=tmp_path / "a.csv", chunk_samples=257, dt_s=0.005)
    assert result.n_samples == 3000 and result.flag_counts["NAN"] == 1
    assert result.estimator == kind
    assert result.figure_path is not None and result.figure_path.stat().st_size > 1000
    data = np.loadtxt(result.out_path, delimiter=",", skiprows=1)
    header = result.out_path.read_text().splitlines()[0]
    assert header == "t_s,roll_rad,pitch_rad,twist_rad,flags"
    est = make_estimator(kind, EstimatorConfig(), 0.005)
    angles, flags = est.estimate_flagged(t, gyro, acc)
    np.testing.assert_allclose(data[:, 1:4], angles, rtol=1e-8, atol=1e-10)
    np.testing.assert_array_equal(data[:, 4], flags)


@settings(max_examples=25, deadline=None)
@given(
    offset_s=st.one_of(st.just(0.0), st.floats(1.0, 4e9), st.integers(1, 4 * 10**9).map(float)),
    unit=st.sampled_from(["s", "ms", "us"]),
    chunk=st.integers(1, 400),
    kind=st.sampled_from(["vqf", "paper"]),
)
def test_estimate_writes_the_logs_timestamps_whatever_the_offset_unit_and_chunk(
    tmp_path_factory: pytest.TempPathFactory, offset_s: float, unit: str, chunk: int, kind: str
) -> None:
    """``t_s`` of the angles CSV is the log's timestamps (in s) bit for bit, from any clock start
    and unit, and the file does not depend on the chunk size (byte for byte).

    Found by estimating a log stamped from a UNIX time (1.7e9 s): every row's ``t_s`` was
    ``1.7e+09`` (written ``%.9g``), so the angles could not be put back on the log's time.
    """
    folder = tmp_path_factory.mktemp("offset")
    t, gyro, acc = _samples(300, seed=3)
    scale = {"s": 1.0, "ms": 1e3, "us": 1e6}[unit]
    log = _write_csv(folder / "log.csv", (offset_s + t) * scale, gyro, acc)
    columns = CsvColumns(time_unit=unit)  # type: ignore[arg-type]
    expected = read_log(log, columns).t_s
    outs = []
    for name, size in (("default.csv", 65536), ("chunked.csv", chunk)):
        result = run_estimate(
            log, kind, out_path=folder / name, columns=columns, figure=False, chunk_samples=size
        )
        outs.append(result.out_path.read_bytes())
    assert outs[0] == outs[1]
    written = np.loadtxt(folder / "default.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(written[:, 0], expected)


def test_estimator_config_from_yaml(tmp_path: Path) -> None:
    """An 'estimator' section or a bare mapping loads; an unknown key names its path."""
    good = tmp_path / "good.yaml"
    good.write_text("estimator:\n  r_angle: 0.001\n  vqf: {tau_acc_s: 1.0}\n")
    assert load_estimator_config(good).r_angle == 0.001
    assert load_estimator_config(good).vqf.tau_acc_s == 1.0
    bad = tmp_path / "bad.yaml"
    bad.write_text("estimator:\n  r_angel: 0.001\n")
    with pytest.raises(ConfigError) as info:
        load_estimator_config(bad)
    assert "estimator.r_angel" in info.value.keys


def test_cli_estimate_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`dancempc estimate LOG --out F` (VQF by default) writes the CSV and the figure."""
    t, gyro, acc = _samples(2000)
    log = _write_csv(tmp_path / "log.csv", t, gyro, acc)
    out = tmp_path / "out" / "angles.csv"
    code = cli.main(["estimate", str(log), "--out", str(out)])
    assert code == 0
    assert out.is_file() and out.with_suffix(".png").is_file()
    assert "2000 samples, vqf estimator" in capsys.readouterr().out
    code = cli.main(
        ["estimate", str(log), "--estimator", "paper", "--out", str(out.with_name("p.csv"))]
    )
    assert code == 0 and "2000 samples, paper estimator" in capsys.readouterr().out


def test_cli_estimate_bad_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A malformed log or a bad config: exit 2, one paragraph naming the problem, no output."""
    bad = tmp_path / "bad.csv"
    bad.write_text(HEADER + "\n0,0,0,0,0,0,9.8\n-1,0,0,0,0,0,9.8\n")
    out = tmp_path / "angles.csv"
    assert cli.main(["estimate", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "line 3" in err and "monotonic" in err and len(err.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".angles*"))
    config = tmp_path / "c.yaml"
    config.write_text("estimator:\n  q_angel: 1\n")
    t, gyro, acc = _samples(20)
    log = _write_csv(tmp_path / "log.csv", t, gyro, acc)
    assert cli.main(["estimate", str(log), "--config", str(config), "--out", str(out)]) == 2
    assert "q_angel" in capsys.readouterr().err
    assert not out.exists()
