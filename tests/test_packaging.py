"""A regular install works outside the clone; licence, citation, version and provenance."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import yaml

import dancempc
from dancempc.cli import main
from dancempc.provenance import config_sha256
from tests.conftest import EXPERIMENTS, REPO

OUTSIDE = """
import json, sys
from pathlib import Path
import dancempc
from dancempc import config, metrics, simulate
here = Path(dancempc.__file__).resolve()
assert here.is_relative_to(Path(sys.argv[1]).resolve()), here
experiment = config.load(sys.argv[2])
assert experiment.plant.kind == "pinocchio"
run = simulate.run(experiment)
print(json.dumps({"urdf": str(experiment.resolve_path(experiment.plant.pinocchio.urdf)),
                  "ticks": len(run.data["t_s"]),
                  "track_rms_m": metrics.compute(run)["track_rms_m"]}))
"""


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(REPO)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (found,) = out.glob("dancempc-*.whl")
    return found


def test_wheel_holds_the_model_and_licence(wheel: Path) -> None:
    """The wheel ships models/ as package data and the LICENSE; its version is the package's."""
    names = zipfile.ZipFile(wheel).namelist()
    assert "dancempc/models/dancer.urdf" in names
    assert "dancempc/models/dancer.yaml" in names
    assert any(n.endswith(".dist-info/licenses/LICENSE") or n.endswith("/LICENSE") for n in names)
    assert wheel.name.startswith(f"dancempc-{dancempc.__version__}-")


def test_installed_package_runs_the_default_plant_outside_the_clone(
    wheel: Path, tmp_path: Path
) -> None:
    """Unpacked wheel, run where there is no models/: the default URDF comes from the package."""
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    work = tmp_path / "elsewhere"
    work.mkdir()
    data = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
    data["duration_s"] = 0.4
    (work / "exp.yaml").write_text(yaml.safe_dump(data))
    env = {**os.environ, "PYTHONPATH": str(site)}
    proc = subprocess.run(
        [sys.executable, "-c", OUTSIDE, str(site), "exp.yaml"],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(result["urdf"]).resolve().is_relative_to(site.resolve())
    assert result["ticks"] == 20  # 0.4 s at 50 Hz
    assert 0.0 <= result["track_rms_m"] < 1.0


def test_version_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"dancempc {dancempc.__version__}"


def test_licence_and_citation() -> None:
    """LICENSE is MIT; CITATION.cff cites this package (same version), the paper and BROAD."""
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    cff = yaml.safe_load((REPO / "CITATION.cff").read_text())
    assert cff["cff-version"] == "1.2.0"
    assert cff["version"] == dancempc.__version__
    titles = " ".join(r["title"] for r in cff["references"])
    assert "Trajectory Correcting Algorithm of Active Dancing Robot" in titles
    assert "BROAD" in titles
    assert any(r.get("doi") == "10.3390/data6070072" for r in cff["references"])


def test_metrics_json_records_provenance(tmp_path: Path) -> None:
    """metrics.json names the version, the git commit and the hash of config.yaml beside it."""
    data = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
    data.update(duration_s=0.4, plant={"kind": "linear"})
    (tmp_path / "exp.yaml").write_text(yaml.safe_dump(data))
    out = tmp_path / "run"
    assert main(["-q", "run", str(tmp_path / "exp.yaml"), "--out", str(out)]) == 0
    record = json.loads((out / "metrics.json").read_text())["provenance"]
    assert record["dancempc_version"] == dancempc.__version__
    assert record["config_sha256"] == config_sha256((out / "config.yaml").read_text())
    source = Path(dancempc.__file__).resolve().parent  # the checkout the package runs from
    head = subprocess.run(
        ["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True, check=False
    )
    if head.returncode == 0:
        assert record["git_sha"] == head.stdout.strip()
        assert isinstance(record["git_dirty"], bool)
    else:
        assert record["git_sha"] is None
