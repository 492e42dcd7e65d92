"""Units on every physical key, and every configuration key described (issue 17 item 4)."""

from __future__ import annotations

import inspect
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from dancempc import config as cfg
from dancempc import units
from dancempc.config_docs import FIELD_DOCS
from dancempc.errors import ConfigError
from tests.conftest import experiment


def _models() -> list[type[BaseModel]]:
    return [
        obj
        for obj in vars(cfg).values()
        if inspect.isclass(obj) and issubclass(obj, BaseModel) and obj.__module__ == cfg.__name__
    ]


def _leaf_keys(model: type[BaseModel], prefix: str = "") -> list[tuple[str, str, type]]:
    """(dotted key, field name, owning model) of every leaf key reachable from ``model``."""
    out = []
    for name, info in model.model_fields.items():
        if name == "base_dir":
            continue
        nested = cfg._models_in(info.annotation)
        if nested:
            sub, suffix = nested[0]
            out += _leaf_keys(sub, f"{prefix}{name}{suffix}.")
        else:
            out.append((f"{prefix}{name}", name, model))
    return out


def test_every_key_is_described_in_the_reference() -> None:
    """Each leaf key has a description (its field's or config_docs'), shown in the reference."""
    reference = cfg.config_reference()
    missing = []
    for key, name, model in _leaf_keys(cfg.ExperimentConfig):
        text = model.model_fields[name].description or FIELD_DOCS.get(f"{model.__name__}.{name}")
        if not text:
            missing.append(key)
        row = next(line for line in reference.splitlines() if line.startswith(f"| `{key}` |"))
        assert not row.rstrip().endswith("|  |"), key
    assert missing == []


def test_config_docs_name_existing_fields_only() -> None:
    fields = {f"{m.__name__}.{n}": m.model_fields[n] for m in _models() for n in m.model_fields}
    stale = [k for k in FIELD_DOCS if k not in fields]
    assert stale == []
    shadowed = [k for k in FIELD_DOCS if fields[k].description]
    assert shadowed == []  # the field's own description wins; do not keep two


def test_reference_lists_the_step_library_and_units() -> None:
    from dancempc.reference import STEP_LIBRARY

    reference = cfg.config_reference()
    for step in STEP_LIBRARY:
        assert f"| `{step}` |" in reference
    for suffix in units.SUFFIX_UNITS:
        assert f"| `_{suffix}` |" in reference


PHYSICAL = [
    (key, name)
    for key, name, _ in _leaf_keys(cfg.ExperimentConfig)
    if units.suffix_of(name) is not None and "[]" not in key and not key.startswith("variability")
]


def test_most_physical_keys_have_a_suffix() -> None:
    """Sanity: the suffix rule covers the config (times, lengths, angles, rates, forces...)."""
    assert len(PHYSICAL) >= 80


def _everything_set() -> cfg.ExperimentConfig:
    """leading_partner with every optional section and value set (so every key has a value)."""
    return experiment(
        "leading_partner",
        duration_s=3.0,
        **{
            "plant.pinocchio.stiffness_nm_per_rad": [600.0, 600.0, 80.0],
            "plant.pinocchio.damping_nms_per_rad": [40.0, 40.0, 6.0],
            "imu.fault_saturation_start_s": 1.0,
            "imu.fault_stuck_start_s": 1.0,
            "estimator.twist_leak_time_constant_s": 1.0,
            "safety.quasi_static_yield_speed_mps": 0.1,
            "intent.following.startup_stiffness_n_per_m": 2500.0,
            "intent.following.brake_force_max_n": 250.0,
            "intent.following.torque_uncertainty_nm": 0.1,
            "safety.inject": {"status": "max_iter", "start_s": 1.0, "duration_s": 0.5},
        },
    )


@pytest.mark.parametrize(("key", "name"), PHYSICAL)
def test_every_suffixed_key_accepts_each_of_its_units(key: str, name: str) -> None:
    """The default value written in every accepted unit loads to the same SI value (rel 1e-12)."""
    base = _everything_set()
    value = cfg.get_path(base.model_dump(mode="python"), key)
    assert value is not None, key
    suffix = units.suffix_of(name)
    assert suffix is not None
    for unit, factor in units.SUFFIX_UNITS[suffix].items():
        if isinstance(value, (list, tuple)):
            written: object = [f"{v / factor!r} {unit}" for v in value]
        else:
            written = f"{value / factor!r} {unit}"
        loaded = cfg.get_path(base.with_updates({key: written}).model_dump(mode="python"), key)
        assert loaded == pytest.approx(value, rel=1e-12, abs=1e-15), (key, unit)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(sorted(units.SUFFIX_UNITS)),
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
    st.sampled_from(["", " ", "  "]),
)
def test_conversion_is_number_times_factor(suffix: str, x: float, space: str) -> None:
    for unit, factor in units.SUFFIX_UNITS[suffix].items():
        assert units.convert(f"k_{suffix}", f"{x!r}{space}{unit}") == pytest.approx(x * factor)
        assert units.convert(f"k_{suffix}", x) == x  # numbers pass unchanged


def test_unknown_unit_is_rejected_naming_key_and_units() -> None:
    base = experiment("ccl_push")
    with pytest.raises(ConfigError) as info:
        base.with_updates({"safety.yaw_rate_limit_radps": "90 furlongs/s"})
    text = str(info.value)
    assert "safety.yaw_rate_limit_radps" in text and "deg/s" in text and "rpm" in text
    with pytest.raises(ConfigError):
        base.with_updates({"intent.gate.on_force_n": "4 deg"})  # an angle unit on a force


def test_issue_example_and_degrees() -> None:
    """'90 deg/s' (rejected before) and friends."""
    base = experiment("ccl_push")
    loaded = base.with_updates(
        {"safety.yaw_rate_limit_radps": "90 deg/s", "intent.gate.dwell_static_s": "350 ms"}
    )
    assert loaded.safety.yaw_rate_limit_radps == pytest.approx(math.pi / 2, rel=1e-12)
    assert loaded.intent.gate.dwell_static_s == pytest.approx(0.35, rel=1e-12)
