import math

import pytest

from dancempc import config as cfg
from dancempc.errors import ConfigError
from tests.conftest import EXPERIMENTS


def _base() -> dict:
    return cfg.read_yaml(EXPERIMENTS / "ccl_push.yaml")


def test_experiments_load():
    """Every experiment YAML in experiments/ validates."""
    loaded = 0
    for path in sorted(EXPERIMENTS.rglob("*.yaml")):
        data = cfg.read_yaml(path)
        if "reference" not in data:  # tuning specs
            continue
        cfg.load(path)
        loaded += 1
    assert loaded >= 7


def test_unknown_key_names_the_path():
    """An unknown nested key is rejected with its dotted path."""
    data = _base()
    data["corrector"]["paper"]["k2"] = 0.3
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert "corrector.paper.k2" in info.value.keys
    assert "unknown key" in str(info.value)


def test_nan_rejected():
    """NaN and infinity are rejected naming the key."""
    data = _base()
    data["intent"] = {"admittance": {"mass_kg": float("nan")}}
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert "intent.admittance.mass_kg" in info.value.keys
    data["intent"] = {"admittance": {"mass_kg": math.inf}}
    with pytest.raises(ConfigError):
        cfg.load_dict(data)


@pytest.mark.parametrize("k1", [1.5, -0.1])
def test_k1_range(k1):
    """k1 outside [0, 1] is rejected, and the message says what is allowed."""
    data = _base()
    data["corrector"]["paper"]["k1"] = k1
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert info.value.keys == ["corrector.paper.k1"]
    assert "equal to" in info.value.problems[0][2]


def test_duplicate_yaml_key(tmp_path):
    """A YAML mapping with a repeated key is rejected."""
    path = tmp_path / "dup.yaml"
    path.write_text("name: a\nname: b\nreference: {routine: [{step: CCL}]}\n")
    with pytest.raises(ConfigError, match="duplicate key"):
        cfg.load(path)


def test_rates_must_be_consistent():
    """The IMU and plant rates must be integer multiples of the control rate."""
    data = _base()
    data["imu"] = {"rate_hz": 130.0}
    with pytest.raises(ConfigError, match="imu.rate_hz"):
        cfg.load_dict(data)


@pytest.mark.parametrize(
    ("sections", "key", "allowed"),
    [
        ({"imu": {"rate_hz": 130.0}}, "imu.rate_hz", "control.rate_hz = 50 Hz"),
        ({"plant": {"rate_hz": 500.0}}, "plant.rate_hz", "imu.rate_hz = 200 Hz"),
        ({"control": {"rate_hz": 300.0}}, "plant.rate_hz", "control.rate_hz = 300 Hz"),
    ],
)
def test_rate_errors_name_the_key_and_the_rate_it_must_divide(sections, key, allowed):
    """A rate that is no integer multiple names itself and the rate it must be a multiple of."""
    data = {**_base(), **sections}
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert info.value.keys == [key]
    assert allowed in str(info.value) and "integer multiple" in str(info.value)


def test_a_sections_own_check_does_not_print_the_section():
    """A check across a section's keys names the section, not its whole contents."""
    data = {**_base(), "safety": {"reduced_speed_mps": 5.0}}
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert info.value.keys == ["safety"]
    assert "safety = {...}: reduced_speed_mps must be <= speed_limit_mps" in str(info.value)


def test_stiffness_positive():
    """Spring stiffness must be > 0."""
    data = _base()
    data["plant"] = {"linear": {"stiffness_nm_per_rad": [600.0, 0.0, 80.0]}}
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert "plant.linear.stiffness_nm_per_rad" in info.value.keys


def test_degrees_are_converted():
    """An angle may be given as '0.5 deg' and is stored in radians."""
    data = _base()
    data["estimator"] = {"deadband": {"pitch_rad": "0.5 deg"}}
    config = cfg.load_dict(data)
    assert config.estimator.deadband.pitch_rad == pytest.approx(math.radians(0.5), rel=1e-12)
    data["estimator"] = {"deadband": {"pitch_rad": "0.5 furlong"}}
    with pytest.raises(ConfigError, match="estimator.deadband.pitch_rad"):
        cfg.load_dict(data)


def test_dump_is_pyyamls_own_text():
    """dump() (libyaml's emitter where PyYAML has it) writes exactly the text of PyYAML's
    pure-Python SafeDumper, for every experiment and for awkward strings (long, multi-line,
    quoted, non-ASCII, YAML keywords), so config.yaml and its provenance hash do not depend on
    whether libyaml is installed."""
    import yaml

    configs = []
    for path in sorted(EXPERIMENTS.rglob("*.yaml")):
        try:
            configs.append(cfg.load(path))
        except ConfigError:  # not an experiment (a tuning study, a parameter file)
            continue
    assert len(configs) > 10
    for text in ("x " * 70, "a\nb: c\n", 'it\'s "quoted"', "Tänzer — 舞", "null", "- 1", ""):
        configs.append(configs[0].with_updates({"description": text}))
    for config in configs:
        data = config.model_dump(mode="json", exclude={"base_dir"})
        assert cfg.dump(config) == yaml.dump(data, Dumper=yaml.SafeDumper, sort_keys=False)


def test_dump_round_trip():
    """dump() produces YAML that loads back to an equal config."""
    config = cfg.load(EXPERIMENTS / "ccl_push.yaml")
    again = cfg.load_dict(cfg.yaml.safe_load(cfg.dump(config)))
    assert again.model_dump(exclude={"base_dir"}) == config.model_dump(exclude={"base_dir"})


def test_with_updates_rejects_missing_key():
    """with_updates() names a key path that does not exist."""
    config = cfg.load(EXPERIMENTS / "ccl_push.yaml")
    with pytest.raises(ConfigError) as info:
        config.with_updates({"corrector.mpc.w_nonexistent": 1.0})
    assert info.value.keys == ["corrector.mpc.w_nonexistent"]
    assert config.with_updates({"corrector.mode": "mpc"}).corrector.mode == "mpc"


def test_readme_config_reference_is_current(repo):
    """The README's configuration reference matches the schema (run `python -m dancempc.config
    --readme README.md` to refresh it)."""
    text = (repo / "README.md").read_text()
    block = text.split(cfg.README_START, 1)[1].split(cfg.README_END, 1)[0]
    assert block.strip() == cfg.config_reference().strip()


def test_the_motion_phase_needs_the_kalman_impedance_estimate():
    """phase_force motion reads the partner's hand from the Kalman estimate: with the ratio
    estimate it is refused, naming the section and what is allowed; with kalman it loads."""
    data = _base()
    data["intent"] = {"following": {"enabled": True, "phase_force": "motion"}}
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert info.value.keys == ["intent.following.phase_force"]
    assert "impedance_estimator 'kalman'" in str(info.value)
    data["intent"]["following"]["impedance_estimator"] = "kalman"
    assert cfg.load_dict(data).intent.following.phase_force == "motion"


def test_the_damping_braking_term_needs_the_braking_reserve_and_the_kalman_estimate():
    """brake_damping takes the damping from the Kalman estimate into the braking reserve: without
    the reserve or with the ratio estimate it is refused under its own key, naming what it
    needs; with both it loads."""
    data = _base()
    data["intent"] = {"following": {"enabled": True, "brake_damping": True}}
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    assert info.value.keys == ["intent.following.brake_damping"]
    assert "brake_reserve" in str(info.value) and "kalman" in str(info.value)
    data["intent"]["following"]["impedance_estimator"] = "kalman"
    with pytest.raises(ConfigError):
        cfg.load_dict(data)
    data["intent"]["following"]["brake_reserve"] = True
    assert cfg.load_dict(data).intent.following.brake_damping is True
