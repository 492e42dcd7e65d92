"""Issue 15: every bad input is a clear error (exit 2), at bounded cost, before anything runs.

Each case of the issue is reproduced here: hostile YAML (alias bombs, huge files, deep nesting,
other encodings), values valid one by one but contradictory, and impossible robot models.
"""

from __future__ import annotations

import shutil

import pytest
import yaml

from dancempc import config as cfg
from dancempc.cli import main
from dancempc.errors import ConfigError
from tests.conftest import EXPERIMENTS, REPO

BASE = (EXPERIMENTS / "ccl_push.yaml").read_text()


def _write(tmp_path, text: str | bytes, name: str = "exp.yaml"):
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def _bomb(section: str, levels: int = 9) -> str:
    """A "billion laughs": 9 ** levels strings from a few hundred bytes."""
    lines = [f"{section}:", '  l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"  l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def _error(path) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        cfg.load(path)
    return info.value


def _only(error: ConfigError) -> tuple[str, object, str]:
    assert len(error.problems) == 1, error.problems
    return error.problems[0]


# ------------------------------------------------------------------------ bounded loading


@pytest.mark.parametrize("section", ["expect", "no_such_section"])
def test_alias_bomb_is_refused_before_it_is_expanded(tmp_path, section):
    """Under `expect:` (free-form) and under an unknown key: refused while still a node graph."""
    path = _write(tmp_path, BASE + _bomb(section))
    key, value, allowed = _only(_error(path))
    assert key == "(yaml)"
    assert f"{cfg.MAX_YAML_NODES:,}" in allowed and "alias" in allowed
    assert "100,000" in value


def test_a_few_aliases_still_load(tmp_path):
    """Anchors and aliases of normal size are YAML and stay allowed."""
    text = BASE.replace(
        "human:", "x-window: &push {start_s: 1.5, duration_s: 1.0, magnitude_n: 10.0}\nhuman:"
    )
    text = text.replace(
        "    - {start_s: 1.5, duration_s: 2.0, ramp_s: 0.3, magnitude_n: 30.0, "
        "direction: [1.0, 0.0]}",
        "    - *push\n    - *push",
    )
    data = cfg.read_yaml(_write(tmp_path, text))
    assert data["human"]["windows"] == [data["x-window"]] * 2


def test_recursive_alias_is_refused(tmp_path):
    key, value, allowed = _only(_error(_write(tmp_path, BASE + "expect: &a {b: [*a]}\n")))
    assert (key, value) == ("(yaml)", "a recursive alias")


def test_file_size_limit_is_stated(tmp_path):
    path = _write(tmp_path, BASE + 'description: "' + "x" * cfg.MAX_YAML_BYTES + '"\n')
    key, value, allowed = _only(_error(path))
    assert key == "(file)"
    assert "1,000,000 bytes" in allowed
    assert value == f"{path.stat().st_size:,} bytes"


@pytest.mark.parametrize("depth", [65, 300, 5000])
def test_deep_nesting_is_refused(tmp_path, depth):
    path = _write(tmp_path, BASE + "expect:\n  x: " + "[" * depth + "]" * depth + "\n")
    key, value, allowed = _only(_error(path))
    assert key == "(yaml)"
    assert f"at most {cfg.MAX_YAML_DEPTH} levels" in allowed


def test_nesting_at_the_limit_loads(tmp_path):
    depth = cfg.MAX_YAML_DEPTH - 3  # the document, expect and x are three levels
    path = _write(tmp_path, BASE + "expect:\n  x: " + "[" * depth + "]" * depth + "\n")
    assert cfg.load(path).expect["x"] is not None


def _imu_log(tmp_path):
    """A short, valid IMU log (CSV, still, 200 Hz)."""
    rows = "".join(f"{0.005 * i:.3f},0,0,0,0,0,9.81\n" for i in range(50))
    return _write(tmp_path, "t_s,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n" + rows, "imu.csv")


@pytest.mark.parametrize("char", ["\x01", "\x07", "\x1b", "\x7f", "\ufffe"])
@pytest.mark.parametrize("command", ["run", "tune", "estimate"])
def test_a_control_character_is_a_yaml_error_for_every_file_read(tmp_path, char, command):
    """Valid UTF-8 that YAML refuses (a control character): exit 2 naming the file.

    PyYAML checks the characters while its reader is made, before the parse; that check was
    outside the error handling, so a tuning spec or an experiment with a stray control
    character ended in a traceback (found by tests/test_hostile_cli.py's raw spec bytes).
    """
    path = _write(tmp_path, BASE.replace("name: ccl_push", f"name: ccl{char}push"))
    key, value, allowed = _only(_error(path)) if command == "run" else ("(yaml)", None, "")
    assert key == "(yaml)"
    argv = {
        "run": ["run", str(path), "--out", str(tmp_path / "out")],
        "tune": ["tune", str(path), "--out", str(tmp_path / "out"), "--trials", "1"],
        "estimate": [
            "estimate", str(_imu_log(tmp_path)), "--config", str(path),
            "--out", str(tmp_path / "a.csv"), "--no-figure",
        ],
    }[command]  # fmt: skip
    assert main(argv) == 2
    assert not (tmp_path / "out").exists() and not (tmp_path / "a.csv").exists()


@pytest.mark.parametrize(
    ("encode", "hint"),
    [
        (lambda t: t.encode("utf-16"), "UTF-16"),
        (lambda t: (t + "# café\n").encode("latin-1"), ""),
        (lambda t: b"\x00\xff\xfe garbage \x80", ""),
    ],
)
def test_non_utf8_names_the_file(tmp_path, encode, hint):
    path = _write(tmp_path, encode(BASE))
    error = _error(path)
    key, value, allowed = _only(error)
    assert key == "(encoding)"
    assert "UTF-8" in allowed and hint in allowed
    assert str(path) in str(error)


def test_utf8_with_byte_order_mark_loads(tmp_path):
    assert cfg.load(_write(tmp_path, "\ufeff" + BASE)).name == "ccl_push"


def test_a_huge_value_gives_a_short_message(tmp_path):
    """The message shows a bad value cut to a few hundred characters, however big it is."""
    text = BASE + "control: {rate_hz: [" + ", ".join(["1"] * 50_000) + "]}\n"
    error = _error(_write(tmp_path, text))
    assert error.keys == ["control.rate_hz"]
    assert len(str(error)) < 1000


# ------------------------------------------------------------------- contradictory values


@pytest.mark.parametrize(
    ("extra", "key", "allowed"),
    [
        (
            "corrector: {mode: mpc, mpc: {w_position: 0, w_heading: 0, w_velocity: 0, "
            "w_accel: 0, w_jerk: 0, w_tilt: 0, w_terminal: 0}}",
            "corrector.mpc.w_position",
            "at least one of",
        ),
        (
            "corrector: {mpc: {reduced_speed_mps: 0.9, speed_limit_mps: 0.3}}",
            "corrector.mpc.reduced_speed_mps",
            "at most speed_limit_mps = 0.3",
        ),
        (
            "safety: {reduced_speed_mps: 0.9, speed_limit_mps: 0.3}",
            "safety",
            "reduced_speed_mps must be <= speed_limit_mps",
        ),
        (
            "plant: {kind: linear, linear: {stiffness_nm_per_rad: [60, 600, 80]}}",
            "plant.linear.stiffness_nm_per_rad",
            "the roll spring must be stiffer than m g l",
        ),
        ("duration_s: 0.001", "duration_s", "at least one control tick"),
        (
            "reference: {tempo_bpm: 1.0e+9, routine: [{step: CCL}]}",
            "reference.routine",
            "at least one control tick",
        ),
        ("duration_s: 1.0e+9", "duration_s", "less than or equal to 3600"),
        ("estimator: {calibration_samples: 1000000000}", "estimator.calibration_samples", "100000"),
        ("estimator: {calibration_samples: 20000}", "estimator.calibration_samples", "60 s"),
        ('safety: {enabled: "no"}', "safety.enabled", "true or false"),
        ('corrector: {mpc: {torso_model: "yes"}}', "corrector.mpc.torso_model", "true or false"),
        ("safety: {enabled: 0}", "safety.enabled", "true or false"),
        ("plant: {rate_hz: 1.0e+9}", "plant.rate_hz", "100000"),
        ("control: {rate_hz: 1.0e+7}", "control.rate_hz", "10000"),
    ],
)
def test_contradictory_values_name_key_value_and_rule(tmp_path, extra, key, allowed):
    text = BASE.replace("corrector:\n  paper: {k1: 0.6}\n  mpc: {k1: 0.6}\n", "")
    text = text.replace("reference:\n  routine:\n    - {step: CCL, duration_s: 6.0}\n", "")
    if not extra.startswith("reference"):
        text += "reference: {routine: [{step: CCL, duration_s: 6.0}]}\n"
    error = _error(_write(tmp_path, text + extra + "\n"))
    assert key in error.keys, error.problems
    assert allowed in str(error)


def test_yaml_booleans_are_still_booleans(tmp_path):
    config = cfg.load(_write(tmp_path, BASE + "safety: {enabled: false}\n"))
    assert config.safety.enabled is False


def test_cli_exits_2_before_simulating(tmp_path, capsys):
    path = _write(tmp_path, BASE + "duration_s: 0.001\n")
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "duration_s = 0.001" in err and "Traceback" not in err
    assert not out.exists()


# ------------------------------------------------------------------- impossible robot models


def _model_copy(tmp_path, urdf_edit=None, params_edit=None):
    urdf = (REPO / "models" / "dancer.urdf").read_text()
    params = (REPO / "models" / "dancer.yaml").read_text()
    if urdf_edit:
        assert urdf_edit[0] in urdf
        urdf = urdf.replace(urdf_edit[0], urdf_edit[1], 1)
    if params_edit:
        assert params_edit[0] in params
        params = params.replace(params_edit[0], params_edit[1], 1)
    _write(tmp_path, urdf, "robot.urdf")
    _write(tmp_path, params, "robot.yaml")
    return BASE + "plant: {pinocchio: {urdf: robot.urdf, params: robot.yaml}}\n"


def _plant_error(path) -> ConfigError:
    from dancempc.robot.model import DancerModel

    experiment = cfg.load(path)
    with pytest.raises(ConfigError) as info:
        DancerModel.from_config(experiment)
    return info.value


def test_negative_mass_in_the_urdf(tmp_path):
    text = _model_copy(tmp_path, ('<mass value="35.0"/>', '<mass value="-35.0"/>'))
    error = _plant_error(_write(tmp_path, text))
    key, value, allowed = _only(error)
    assert "mass" in key and value == -35.0 and allowed == ">= 0 kg"
    assert "robot.urdf" in str(error)


def test_negative_mass_in_the_params(tmp_path):
    text = _model_copy(tmp_path, params_edit=("torso_mass_kg: 19.2", "torso_mass_kg: -19.2"))
    error = _plant_error(_write(tmp_path, text))
    assert error.keys == ["urdf_check.torso_mass_kg"]
    assert "greater than 0" in str(error)


def test_pinocchio_spring_weaker_than_mgl(tmp_path):
    text = BASE + "plant: {pinocchio: {stiffness_nm_per_rad: [600, 50, 80]}}\n"
    key, value, allowed = _only(_plant_error(_write(tmp_path, text)))
    assert key == "plant.pinocchio.stiffness_nm_per_rad"
    assert value == [600.0, 50.0, 80.0]
    assert "pitch spring must be stiffer than the model's m g l" in allowed


def test_params_file_spring_weaker_than_mgl(tmp_path):
    text = _model_copy(
        tmp_path,
        params_edit=(
            "stiffness_nm_per_rad: [600.0, 600.0, 80.0]",
            "stiffness_nm_per_rad: [60, 60, 80]",
        ),
    )
    key, _, allowed = _only(_plant_error(_write(tmp_path, text)))
    assert key.startswith("stiffness_nm_per_rad")
    assert "roll and pitch" in allowed


def test_shipped_experiments_still_load():
    for path in sorted(EXPERIMENTS.rglob("*.yaml")):
        data = yaml.safe_load(path.read_text())
        if "reference" in data:  # experiments (not tuning specs)
            cfg.load(path)


def test_copy_helper_is_self_contained(tmp_path):
    """The model copies above are complete: the unchanged copy loads and builds."""
    from dancempc.robot.model import DancerModel

    path = _write(tmp_path, _model_copy(tmp_path))
    DancerModel.from_config(cfg.load(path))
    shutil.rmtree(tmp_path)


# ----------------------------------------------------------------------- logs (estimate)


def _hdf5(tmp_path, build):
    import h5py
    import numpy as np

    path = tmp_path / "log.hdf5"
    with h5py.File(path, "w") as f:
        f["imu_gyr"] = np.zeros((50, 3))
        f["imu_acc"] = np.tile([0.0, 0.0, 9.81], (50, 1))
        f.attrs["sampling_rate"] = 100.0
        build(f, np)
    return path


def _set_attr(value):
    def build(f, np):
        f.attrs["sampling_rate"] = value

    return build


def _replace(key, make):
    def build(f, np):
        del f[key]
        make(f, np)

    return build


@pytest.mark.parametrize(
    ("build", "words"),
    [
        (_set_attr("fast"), "sampling_rate"),
        (_set_attr(b"100"), "sampling_rate"),
        (_set_attr([100.0, 200.0]), "sampling_rate"),
        (_set_attr(-5.0), "sampling_rate"),
        (_set_attr(float("nan")), "sampling_rate"),
        (_replace("imu_gyr", lambda f, np: f.create_group("imu_gyr")), "not a dataset"),
        (
            _replace("imu_acc", lambda f, np: f.create_dataset("imu_acc", data=[b"a"] * 50)),
            "not real numbers",
        ),
        (
            _replace("imu_acc", lambda f, np: f.create_dataset("imu_acc", data=np.zeros(50))),
            "must be (N, 3)",
        ),
        (
            _replace("imu_gyr", lambda f, np: f.create_dataset("imu_gyr", data=np.zeros((50, 4)))),
            "must be (N, 3)",
        ),
    ],
)
def test_malformed_hdf5_exits_2_naming_the_problem(tmp_path, capsys, build, words):
    path = _hdf5(tmp_path, build)
    assert main(["estimate", str(path), "--out", str(tmp_path / "a.csv")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and words in err and "Traceback" not in err
    assert not (tmp_path / "a.csv").exists()


def test_a_one_element_sampling_rate_array_is_read(tmp_path):
    from dancempc.logs import open_log

    path = _hdf5(tmp_path, _set_attr([200.0]))
    assert open_log(path).sampling_rate_hz == 200.0
