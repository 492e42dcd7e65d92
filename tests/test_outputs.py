"""Issue 15: output paths are checked before any work; nothing a user made is overwritten.

`run`, `compare`, `estimate` and `tune` refuse (exit 2) an --out that is a file, a symbolic link,
not writable, a non-empty directory they did not make, or the command's own input; checks run
before simulating, so a refused --out loses nothing. Stale temporaries of a killed dancempc
(recognisably named, their process gone) are removed at the next start, and nothing else.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from dancempc import rundir, simulate
from dancempc.cli import main
from dancempc.errors import OutputError
from tests.conftest import EXPERIMENTS

DATA = Path(__file__).resolve().parent / "data"
HEADER = "t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z"


def _experiment(tmp_path: Path) -> Path:
    data = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
    data.update({"plant": {"kind": "linear"}, "duration_s": 0.2})
    data["estimator"] = {"calibration_samples": 20}
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _log(tmp_path: Path) -> Path:
    t = np.arange(400) * 0.005
    table = np.zeros((400, 7))
    table[:, 0] = t
    table[:, 3] = 0.01  # gyro z [rad/s]
    table[:, 6] = 9.81  # acc z [m/s^2]
    path = tmp_path / "m.csv"
    np.savetxt(path, table, delimiter=",", header=HEADER, comments="", fmt="%.9g")
    return path


def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail the test if anything is simulated (the check must come first)."""

    def refuse(*args, **kwargs):
        raise AssertionError("simulated before the output was checked")

    monkeypatch.setattr(simulate, "run", refuse)


def _bad_outs(tmp_path: Path) -> dict[str, Path]:
    a_file = tmp_path / "a_file"
    a_file.write_text("mine\n")
    target = tmp_path / "target"
    target.mkdir()
    link = tmp_path / "link"
    link.symlink_to(target, target_is_directory=True)
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine\n")
    return {
        "file": a_file,
        "symlink": link,
        "non-empty": full,
        "under a file": a_file / "out",
        "unwritable": Path("/proc/dancempc-out"),
    }


@pytest.mark.parametrize("command", ["run", "compare"])
@pytest.mark.parametrize("case", ["file", "symlink", "non-empty", "under a file", "unwritable"])
def test_bad_out_exits_2_before_simulating(tmp_path, capsys, no_simulation, command, case):
    exp = _experiment(tmp_path)
    out = _bad_outs(tmp_path)[case]
    assert main([command, str(exp), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"output {out}" in err and "Traceback" not in err
    assert (tmp_path / "a_file").read_text() == "mine\n"
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine\n"
    assert list((tmp_path / "target").iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder_is_refused(tmp_path, no_simulation):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        assert main(["run", str(_experiment(tmp_path)), "--out", str(folder / "out")]) == 2
    finally:
        folder.chmod(0o700)


def test_estimate_never_replaces_its_input(tmp_path, capsys):
    log = _log(tmp_path)
    before = log.read_bytes()
    for extra in ([], ["--force"]):
        assert main(["estimate", str(log), "--out", str(log), *extra]) == 2
        assert "is the input" in capsys.readouterr().err
    assert log.read_bytes() == before
    # Through another spelling of the same path, too.
    other = tmp_path / "sub" / ".." / "m.csv"
    (tmp_path / "sub").mkdir()
    assert main(["estimate", str(log), "--out", str(other), "--force"]) == 2
    assert log.read_bytes() == before


def test_estimate_never_overwrites_a_users_png_or_csv(tmp_path, capsys):
    log = _log(tmp_path)
    out = tmp_path / "angles.csv"
    png = tmp_path / "angles.png"
    png.write_bytes(b"a user's picture")
    assert main(["estimate", str(log), "--out", str(out)]) == 2
    assert "angles.png" in capsys.readouterr().err
    assert png.read_bytes() == b"a user's picture" and not out.exists()
    png.unlink()
    assert main(["estimate", str(log), "--out", str(out)]) == 0
    first = out.read_bytes()
    out.write_text("edited by the user\n")
    assert main(["estimate", str(log), "--out", str(out)]) == 2
    assert out.read_text() == "edited by the user\n"
    assert main(["estimate", str(log), "--out", str(out), "--force"]) == 0
    assert out.read_bytes() == first


@pytest.mark.parametrize("case", ["non-empty", "symlink", "under a file", "unwritable"])
def test_estimate_bad_out(tmp_path, capsys, case):
    log = _log(tmp_path)
    out = _bad_outs(tmp_path)[case]
    assert main(["estimate", str(log), "--out", str(out), "--force"]) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert (tmp_path / "a_file").read_text() == "mine\n"


def test_estimate_out_ending_in_png_is_refused(tmp_path, capsys):
    assert main(["estimate", str(_log(tmp_path)), "--out", str(tmp_path / "x.png")]) == 2
    assert "where the figure goes" in capsys.readouterr().err


def _tune_spec(tmp_path: Path) -> Path:
    data = yaml.safe_load((DATA / "tune_small.yaml").read_text())
    data["experiments"] = [{"path": str((EXPERIMENTS / "ccl_push.yaml").resolve())}]
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_tune_refuses_a_directory_it_did_not_make(tmp_path, capsys, monkeypatch):
    from dancempc import tune_cli

    def refuse(*args, **kwargs):
        raise AssertionError("tuned before the output was checked")

    monkeypatch.setattr(tune_cli, "run_tune_modes", refuse)
    out = tmp_path / "results"
    out.mkdir()
    mine = {name: f"user's {name}\n" for name in ("trials.csv", "summary.json", "best.yaml")}
    for name, text in mine.items():
        (out / name).write_text(text)
    assert main(["tune", str(_tune_spec(tmp_path)), "--out", str(out), "--trials", "1"]) == 2
    assert "did not write" in capsys.readouterr().err
    assert {p.name: p.read_text() for p in out.iterdir()} == mine


def test_claim_output_dir_reopens_only_its_own(tmp_path):
    out = tmp_path / "study"
    assert rundir.claim_output_dir(out, "tune") == out
    (out / "trials.csv").write_text("written by tune\n")
    assert rundir.claim_output_dir(out, "tune") == out  # a resumed study
    with pytest.raises(OutputError, match="did not write"):
        rundir.claim_output_dir(out, "other-command")
    with pytest.raises(OutputError, match="symbolic link"):
        link = tmp_path / "link"
        link.symlink_to(out)
        rundir.claim_output_dir(link, "tune")


def test_stale_temporaries_are_removed_and_nothing_else(tmp_path):
    dead = _dead_pid()
    stale_dir = tmp_path / f".run.tmp-dancempc-{dead}-abc123"
    stale_dir.mkdir()
    (stale_dir / "timeseries.csv").write_bytes(b"x" * 1000)
    stale_file = tmp_path / f".m.angles.csv.tmp-dancempc-{dead}-0f0f0f0f"
    stale_file.write_text("half")
    live = tmp_path / f".run.tmp-dancempc-{os.getpid()}-zzz"
    live.mkdir()
    keep = [
        tmp_path / f".run.tmp-{dead}-abc",  # not our tag
        tmp_path / f"run.tmp-dancempc-{dead}-abc",  # not hidden
        tmp_path / "notes.txt",
    ]
    for path in keep:
        path.write_text("mine")
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / "precious").write_text("mine")
    stale_link = tmp_path / f".x.tmp-dancempc-{dead}-link"
    stale_link.symlink_to(outside, target_is_directory=True)
    removed = rundir.clean_stale_temporaries(tmp_path)
    assert sorted(removed) == sorted([stale_dir, stale_file, stale_link])
    assert live.is_dir() and all(p.read_text() == "mine" for p in keep)
    assert (outside / "precious").read_text() == "mine"  # a link is unlinked, not followed


def test_run_cleans_a_killed_runs_temporary_at_start(tmp_path):
    stale = tmp_path / f".old.tmp-dancempc-{_dead_pid()}-abcd"
    stale.mkdir()
    (stale / "timeseries.csv").write_text("half-written\n")
    assert main(["run", str(_experiment(tmp_path)), "--out", str(tmp_path / "new")]) == 0
    assert not stale.exists()
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_estimate_cleans_its_own_stale_temporary(tmp_path):
    log = _log(tmp_path)
    stale = tmp_path / f".angles.csv.tmp-dancempc-{_dead_pid()}-00ff00ff"
    stale.write_text("t_s,roll_rad\n" * 1000)
    assert main(["estimate", str(log), "--out", str(tmp_path / "angles.csv")]) == 0
    assert not stale.exists()


def test_a_sigkilled_estimate_leaves_a_temporary_the_next_start_removes(tmp_path):
    """The issue's case: SIGKILL while writing left a hidden temporary for ever."""
    import signal
    import time

    n = 100_000
    t = np.arange(n) * 0.005
    table = np.zeros((n, 7))
    table[:, 0] = t
    table[:, 6] = 9.81
    log = tmp_path / "big.csv"
    np.savetxt(log, table, delimiter=",", header=HEADER, comments="", fmt="%.6g")
    out = tmp_path / "angles.csv"
    argv = [sys.executable, "-m", "dancempc.cli", "estimate", str(log), "--out", str(out)]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300.0
    while time.monotonic() < deadline and proc.poll() is None:
        if [p for p in tmp_path.iterdir() if ".tmp-dancempc-" in p.name]:
            break
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait(60)
    left = [p for p in tmp_path.iterdir() if ".tmp-dancempc-" in p.name]
    if not left:
        pytest.skip("the estimate finished before it could be killed")
    assert not out.exists()
    assert main(["estimate", str(log), "--out", str(out), "--no-figure"]) == 0
    assert not [p for p in tmp_path.iterdir() if ".tmp-dancempc-" in p.name]
    assert out.is_file()
