"""Shipped estimator presets (issue 14): experiments/estimators/*.yaml."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dancempc import cli
from dancempc.estimate import broad_rmse_deg, load_estimator_config, make_estimator
from dancempc.logs import read_broad_reference, read_log

PRESETS = Path(__file__).resolve().parents[1] / "experiments" / "estimators"


def _broad(name: str) -> Path | None:
    from tests.conftest import shared_data_candidates

    for folder in (base / "imu" / "broad" for base in shared_data_candidates()):
        if (folder / name).is_file():
            return folder / name
    return None


def test_every_preset_loads() -> None:
    """Each shipped preset is a valid estimator section."""
    files = sorted(PRESETS.glob("*.yaml"))
    assert files
    for path in files:
        load_estimator_config(path)


def test_paper_broad_preset_is_the_documented_one() -> None:
    """paper_broad.yaml selects the paper filter with Euler-angle rates."""
    cfg = load_estimator_config(PRESETS / "paper_broad.yaml")
    assert cfg.kind == "paper" and cfg.euler_rates


@pytest.mark.parametrize(
    "trial",
    ["12_undisturbed_slow_translation_C", "14_undisturbed_slow_translation_with_breaks_B"],
)
def test_paper_broad_within_2_deg_on_slow_translation(trial: str) -> None:
    """With the preset the paper filter stays <= 2.0 deg on the slow translation trials (12 is
    in the tune split, 14 is check-only); the robot defaults do worse on 14 (> 2 deg)."""
    path = _broad(f"{trial}.hdf5")
    if path is None:
        pytest.skip("BROAD data not available")
    log = read_log(path)
    ref = read_broad_reference(path)
    dt = 1.0 / ref.sampling_rate_hz
    cfg = load_estimator_config(PRESETS / "paper_broad.yaml")
    angles = make_estimator("paper", cfg, dt).estimate(log.t_s, log.gyro_radps, log.acc_mps2)
    rmse = broad_rmse_deg(angles[:, 0], angles[:, 1], ref.quat_wxyz, ref.movement)
    assert rmse["inclination"] <= 2.0
    if trial.startswith("14"):
        robot = make_estimator("paper", load_estimator_config(None), dt).estimate(
            log.t_s, log.gyro_radps, log.acc_mps2
        )
        worse = broad_rmse_deg(robot[:, 0], robot[:, 1], ref.quat_wxyz, ref.movement)
        assert worse["inclination"] > 2.0


def test_paper_broad_preset_through_the_command(tmp_path: Path) -> None:
    """`dancempc estimate LOG --estimator paper --config paper_broad.yaml` runs (exit 0)."""
    path = _broad("12_undisturbed_slow_translation_C.hdf5")
    if path is None:
        pytest.skip("BROAD data not available")
    out = tmp_path / "a.csv"
    args = ["estimate", str(path), "--estimator", "paper", "--no-figure", "--out", str(out)]
    assert cli.main([*args, "--config", str(PRESETS / "paper_broad.yaml")]) == 0
    data = np.loadtxt(out, delimiter=",", skiprows=1, max_rows=1000)
    assert data.shape[1] == 5 and np.all(np.isfinite(data))
