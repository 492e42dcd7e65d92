"""The CLI end to end in a temporary folder."""

import csv
import json
import subprocess
import sys

import pytest
import yaml

from dancempc.cli import main
from dancempc.simulate import COLUMNS
from tests.conftest import EXPERIMENTS

REQUIRED = [
    "t_s", "x_m", "y_m", "theta_rad", "x_des_m", "y_des_m", "theta_des_rad",
    "x_ref_m", "y_ref_m", "theta_ref_rad", "vx_cmd_mps", "vy_cmd_mps", "omega_cmd_radps",
    "roll_rad", "pitch_rad", "twist_rad", "roll_rel_rad", "pitch_rel_rad", "twist_rel_rad",
    "force_x_n", "force_y_n", "torque_z_nm", "human_force_x_n", "human_force_y_n",
    "solve_time_s", "solver_status", "fallback", "wheel_speed_ratio_max",
]  # fmt: skip


def _short_experiment(tmp_path, **changes):
    data = yaml.safe_load((EXPERIMENTS / "ccl_push.yaml").read_text())
    data["plant"] = {"kind": "linear"}
    data["duration_s"] = 2.0
    for key, value in changes.items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    path = tmp_path / "exp.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_run_writes_a_complete_directory(tmp_path, capsys):
    """`dancempc run` writes config.yaml, timeseries.csv, metrics.json and four PNGs."""
    exp = _short_experiment(tmp_path)
    out = tmp_path / "out"
    assert main(["run", str(exp), "--mode", "paper", "--out", str(out), "--seed", "3"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"config.yaml", "timeseries.csv", "metrics.json"} <= names
    assert len([n for n in names if n.endswith(".png")]) == 4
    with (out / "timeseries.csv").open() as handle:
        rows = list(csv.reader(handle))
    assert set(REQUIRED) <= set(rows[0])
    assert rows[0] == list(COLUMNS)
    assert len(rows) - 1 == 100  # 2 s at 50 Hz
    values = json.loads((out / "metrics.json").read_text())
    for key in ("track_rms_m", "track_final_m", "force_rms_n", "force_peak_n"):
        assert key in values
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["seed"] == 3
    assert "track_rms_m" in capsys.readouterr().out
    # The saved config runs again unchanged.
    assert main(["run", str(out / "config.yaml"), "--out", str(tmp_path / "again")]) == 0


@pytest.mark.parametrize(
    ("key", "value", "named"),
    [
        ("corrector.paper.k9", 0.1, "corrector.paper.k9"),
        ("intent.admittance.mass_kg", float("nan"), "intent.admittance.mass_kg"),
        ("corrector.paper.k1", 1.5, "corrector.paper.k1"),
    ],
)
def test_bad_config_exits_2_and_writes_nothing(tmp_path, capsys, key, value, named):
    """Unknown key, NaN, k1 = 1.5: exit 2, the key is named, no run directory."""
    exp = _short_experiment(tmp_path, **{key: value})
    out = tmp_path / "out"
    assert main(["run", str(exp), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert named in err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["exp.yaml"]


def test_bad_path_exits_2(tmp_path, capsys):
    """A missing experiment file: exit 2 with a message naming it."""
    assert main(["run", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "o")]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_console_script(tmp_path):
    """The installed `dancempc` entry point runs as a subprocess."""
    proc = subprocess.run(
        [sys.executable, "-m", "dancempc.cli", "run", str(tmp_path / "missing.yaml")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert "missing.yaml" in proc.stderr


def test_set_overrides_are_validated_and_recorded(tmp_path, capsys):
    """--set applies dotted keys (values read as YAML, units too) and config.yaml records them."""
    exp = _short_experiment(tmp_path)
    out = tmp_path / "out"
    argv = ["run", str(exp), "--out", str(out), "-q", "--set", "corrector.mpc.horizon=12"]
    argv += ["--set", "intent.gate.dwell_static_s=0.2", "--set", "description=a b"]
    assert main(argv) == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["corrector"]["mpc"]["horizon"] == 12
    assert saved["intent"]["gate"]["dwell_static_s"] == 0.2
    assert saved["description"] == "a b"


@pytest.mark.parametrize(
    ("item", "named"),
    [
        ("corrector.mpc.horizn=3", "corrector.mpc.horizn"),
        ("corrector.mpc.horizon=1", "corrector.mpc.horizon"),
        ("corrector.mpc.horizon", "KEY=VALUE"),
        ("seed=[1", "seed"),
    ],
)
def test_bad_set_exits_2_and_writes_nothing(tmp_path, capsys, item, named):
    exp = _short_experiment(tmp_path)
    out = tmp_path / "out"
    assert main(["compare", str(exp), "--out", str(out), "--set", item]) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()


def test_verbosity_flags_anywhere():
    """-v/-q count before and after the subcommand, for every subcommand."""
    from dancempc.cli import build_parser, verbosity

    parser = build_parser()
    assert verbosity(parser.parse_args(["-v", "run", "x.yaml", "-v"])) == 2
    assert verbosity(parser.parse_args(["run", "x.yaml", "-q"])) == -1
    for command, rest in (("compare", ["x"]), ("plot", ["d"]), ("estimate", ["l"])):
        assert verbosity(parser.parse_args([command, *rest, "-vv"])) == 2
    assert verbosity(parser.parse_args(["tune", "s.yaml", "--quiet"])) == -1


def test_outputs_follow_the_umask(tmp_path):
    """Run directories and files get the user's umask permissions, not tempfile's 0700/0600."""
    import os
    import stat

    exp = _short_experiment(tmp_path)
    old = os.umask(0o027)
    try:
        assert main(["run", str(exp), "--out", str(tmp_path / "out"), "-q"]) == 0
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "out").stat().st_mode) == 0o750
    assert stat.S_IMODE((tmp_path / "out" / "metrics.json").stat().st_mode) == 0o640


def _imu_csv(path):
    import numpy as np

    rng = np.random.default_rng(0)
    t = np.arange(400) * 0.005
    table = np.column_stack(
        [
            t,
            0.01 * rng.standard_normal((400, 3)),
            [0.0, 0.0, 9.81] + 0.05 * rng.standard_normal((400, 3)),
        ]
    )
    np.savetxt(path, table, delimiter=",", header="t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z",
               comments="", fmt="%.9g")  # fmt: skip
    return path


def test_estimate_set_and_default_output_under_runs(tmp_path, monkeypatch, capsys):
    """estimate --set changes the estimator settings (validated); without --out, output goes
    under runs/ (not the working directory itself)."""
    log = _imu_csv(tmp_path / "imu.csv")
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    argv = ["estimate", str(log), "--no-figure", "--set", "estimator.deadband.roll_rad=0.2 deg"]
    assert main(argv) == 0
    assert [p.name for p in work.iterdir()] == ["runs"]
    (out,) = (work / "runs").iterdir()
    assert out.name.startswith("estimate-imu-") and out.name.endswith(".angles.csv")
    assert main(["estimate", str(log), "--no-figure", "--set", "deadband.rol_rad=1"]) == 2
    assert "deadband.rol_rad" in capsys.readouterr().err


def test_set_reaches_subcommands_of_other_modules():
    """Commands registered by other modules that load an experiment get --set too."""
    from dancempc.cli import SET_COMMANDS, build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._actions[-1])))
    for name in SET_COMMANDS:
        if name in sub.choices:
            assert any("--set" in a.option_strings for a in sub.choices[name]._actions), name


def test_every_mode_option_offers_every_mode():
    """Each subcommand with ``--mode`` offers the modes of dancempc.modes.MODES, no fewer
    (``serve`` offered paper and mpc only: the paper_feedback ablation could not run on a
    robot except through --set)."""
    from dancempc.cli import build_parser
    from dancempc.modes import MODES

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._actions[-1])))
    seen = []
    for name, command in sub.choices.items():
        for action in command._actions:
            if "--mode" in action.option_strings:
                assert tuple(action.choices) == MODES, name
                seen.append(name)
    assert {"run", "serve"} <= set(seen), seen


def test_each_command_imports_only_its_own_module():
    """SUBCOMMAND_MODULES is the truth (each module registers exactly the commands it lists),
    and a command imports its own module only: ``serve`` neither the tuner (Optuna) nor the
    estimators (VQF); ``run`` none of them; no command (help) every one."""
    import argparse
    import importlib

    from dancempc.cli import CORE_COMMANDS, SUBCOMMAND_MODULES

    for name, commands in SUBCOMMAND_MODULES.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(name).add_parser(sub)
        assert tuple(sub.choices) == commands, name
        assert not set(commands) & set(CORE_COMMANDS)
    probe = (
        "import sys; from dancempc.cli import build_parser, CORE_COMMANDS; "
        "c = sys.argv[1] or None; build_parser(c not in CORE_COMMANDS, c); "
        "from dancempc.cli import SUBCOMMAND_MODULES as S; "
        "print(' '.join(sorted(m for m in sys.modules if m in S or m in ('optuna', 'vqf'))))"
    )

    def imported(command: str) -> set[str]:
        out = subprocess.run(
            [sys.executable, "-c", probe, command], capture_output=True, text=True, check=True
        )
        return set(out.stdout.split())

    assert imported("serve") == {"dancempc.runtime.cli"}
    assert imported("run") == set()
    assert imported("tune") == {"dancempc.tune_cli"}
    assert imported("") >= set(SUBCOMMAND_MODULES)


def test_the_command_line_freezes_its_heap_before_exit_and_a_caller_keeps_its_own(tmp_path):
    """The command (``argv`` None: the console script, ``python -m dancempc.cli``) ends with
    its objects frozen out of the collector, so the interpreter's finalisation does not collect
    them one by one, also when the command fails; ``main(argv)`` called by a program leaves
    the program's collector as it was."""
    import gc

    code = (
        "import gc, sys\n"
        "from dancempc.cli import main\n"
        "sys.argv = ['dancempc', 'plot', sys.argv[1]]\n"
        "code = main()\n"
        "print(code, gc.get_freeze_count() > 1000)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["2", "True"]  # an empty folder is no run directory: exit 2
    before = gc.get_freeze_count()
    assert main(["plot", str(tmp_path)]) == 2
    assert gc.get_freeze_count() == before


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--dt", "0"], "--dt must be a finite sample period > 0 [s], got 0.0"),
        (["--dt", "nan"], "--dt must be a finite sample period > 0 [s], got nan"),
        (["--dt", "inf"], "--dt must be a finite sample period > 0 [s], got inf"),
        (["--chunk-samples", "0"], "--chunk-samples must be >= 1, got 0"),
    ],
)
def test_estimate_bad_number_names_the_option_and_its_value(tmp_path, capsys, args, named):
    """Exit 2 naming the one bad option and its value (was one message for both options)."""
    log = tmp_path / "imu.csv"
    log.write_text("t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,0,0,0,0,0,9.8\n")
    out = tmp_path / "angles.csv"
    assert main(["estimate", str(log), "--out", str(out), "--no-figure", *args]) == 2
    assert named in capsys.readouterr().err
    assert not out.exists()
