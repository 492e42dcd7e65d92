"""Human variability (issue 18): distributions in the experiment YAML, drawn per seed."""

import math

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc import variability
from dancempc.errors import ConfigError
from tests.conftest import EXPERIMENTS

BASE = {
    "name": "var",
    "seed": 3,
    "reference": {"routine": [{"step": "CCL", "duration_s": 6.0}]},
    "human": {
        "windows": [
            {
                "start_s": {"dist": "uniform", "low": 1.0, "high": 2.0},
                "magnitude_n": {"dist": "normal", "mean": 30.0, "std": 5.0, "low": 10.0},
                "direction": {"dist": "uniform", "low": -0.3, "high": 0.3},
                "duration_s": 2.0,
                "ramp_s": 0.3,
            }
        ]
    },
}


def _load(data=None):
    return cfg.load_dict(yaml.safe_load(yaml.safe_dump(data or BASE)))


def test_plain_numbers_stay_fixed():
    """An experiment without distributions has no variability and resolves to itself."""
    config = cfg.load(EXPERIMENTS / "ccl_push.yaml")
    assert config.variability == {}
    assert variability.resolve(config) is config


def test_inline_distributions_move_to_variability_with_nominal_in_place():
    """Loading leaves the nominal value at the key and the distribution in ``variability``."""
    config = _load()
    w = config.human.windows[0]
    assert set(config.variability) == {
        "human.windows.0.start_s",
        "human.windows.0.magnitude_n",
        "human.windows.0.direction",
    }
    assert w.start_s == pytest.approx(1.5)
    assert w.magnitude_n == pytest.approx(30.0)
    assert w.direction == pytest.approx((1.0, 0.0))


def test_dump_and_load_round_trip():
    """``dump`` writes a config that loads back equal (distributions included)."""
    config = _load()
    again = cfg.load_dict(yaml.safe_load(cfg.dump(config)))
    assert again == config


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**31 - 1))
def test_draws_are_reproducible_and_within_bounds(seed):
    """Same seed, same draws; every draw lies within its distribution's bounds."""
    config = _load()
    a, b = variability.draw(config, seed), variability.draw(config, seed)
    assert a == b
    assert 1.0 <= a["human.windows.0.start_s"] <= 2.0
    assert a["human.windows.0.magnitude_n"] >= 10.0
    assert -0.3 <= a["human.windows.0.direction"] <= 0.3
    resolved = variability.resolve(config, seed)
    w = resolved.human.windows[0]
    assert resolved.variability == {}
    assert w.magnitude_n == a["human.windows.0.magnitude_n"]
    assert math.atan2(w.direction[1], w.direction[0]) == pytest.approx(
        a["human.windows.0.direction"], abs=1e-12
    )


def test_each_key_has_its_own_stream():
    """Adding a distribution does not change the draws of the others."""
    config = _load()
    more = yaml.safe_load(yaml.safe_dump(BASE))
    more["human"]["windows"][0]["torque_nm"] = {"dist": "uniform", "low": -1.0, "high": 1.0}
    wider = _load(more)
    for seed in range(5):
        a, b = variability.draw(config, seed), variability.draw(wider, seed)
        for key, value in a.items():
            assert b[key] == value


def test_modes_meet_the_same_person():
    """The draw depends on the seed only, not on the mode (paired comparisons)."""
    config = _load()
    paper = variability.resolve(config.with_updates({"corrector.mode": "paper"}))
    mpc = variability.resolve(config.with_updates({"corrector.mode": "mpc"}))
    assert paper.human == mpc.human


def test_truncated_normal_has_the_right_moments():
    """10 000 draws of N(30, 5) truncated at 10: mean 30 +- 0.2, std 5 +- 0.2 (the bound is 4 std
    away, so truncation moves the moments by < 1e-3)."""
    d = variability.Distribution(dist="normal", mean=30.0, std=5.0, low=10.0)
    rng = np.random.default_rng(0)
    x = np.array([d.sample(rng) for _ in range(10_000)])
    assert x.min() >= 10.0
    assert abs(x.mean() - 30.0) < 0.2
    assert abs(x.std() - 5.0) < 0.2


def _bad(path, value):
    data = yaml.safe_load(yaml.safe_dump(BASE))
    *parents, last = path.split(".")
    node = data
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node.setdefault(part, {})
    node[last] = value
    with pytest.raises(ConfigError) as info:
        cfg.load_dict(data)
    return info.value


def test_distribution_where_none_is_allowed_names_the_key():
    """A distribution on a key that may not vary is rejected, naming the key and the allowed."""
    error = _bad("reference.tempo_bpm", {"dist": "uniform", "low": 20.0, "high": 40.0})
    assert "reference.tempo_bpm" in error.keys
    assert "human.windows" in str(error)


def test_incomplete_distribution_is_rejected():
    """A normal without std is rejected with the key path."""
    error = _bad("human.windows.0.magnitude_n", {"dist": "normal", "mean": 30.0})
    assert any("magnitude_n" in k for k in error.keys)
    assert "std" in str(error)


def test_distribution_that_can_draw_a_forbidden_value_is_rejected():
    """N(5, 5) unbounded can draw a negative force magnitude: rejected, suggesting bounds."""
    error = _bad("human.windows.0.magnitude_n", {"dist": "normal", "mean": 5.0, "std": 5.0})
    assert "variability.human.windows.0.magnitude_n" in error.keys
    assert "low/high" in str(error)


def test_leading_partner_parameters_vary():
    """Stiffness, damping and lead time of a leading partner may vary."""
    data = cfg.read_yaml(EXPERIMENTS / "leading_partner.yaml")
    data["human"]["leading"]["stiffness_n_per_m"] = {
        "dist": "normal",
        "mean": 150.0,
        "std": 30.0,
        "low": 50.0,
        "high": 400.0,
    }
    data["human"]["leading"]["time_shift_s"] = {"dist": "uniform", "low": 0.0, "high": 0.6}
    config = cfg.load_dict(data)
    draws = {variability.resolve(config, s).human.leading.stiffness_n_per_m for s in range(6)}
    assert len(draws) == 6
    assert all(50.0 <= k <= 400.0 for k in draws)
