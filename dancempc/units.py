"""Units in configuration values: ``"90 deg/s"``, ``"250 mm/s"``, ``"20 ms"``.

Every configuration key whose name ends in a unit suffix (:data:`SUFFIX_UNITS`: ``_s``, ``_m``,
``_rad``, ``_radps``, ...) holds that SI unit inside, and its YAML value may instead be a string
with any unit listed for that suffix; it is converted on load. A vector key (e.g.
``gyro_bias_radps``) converts each string element. This table is the single source of truth; the
README's configuration reference prints it.
"""

from __future__ import annotations

import math
import re
from typing import Any

__all__ = ["SUFFIX_UNITS", "convert", "suffix_of", "units_help"]

_DEG = math.pi / 180.0

SUFFIX_UNITS: dict[str, dict[str, float]] = {
    "s": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "min": 60.0},
    "m": {"m": 1.0, "cm": 1e-2, "mm": 1e-3},
    "mps": {"m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3, "km/h": 1.0 / 3.6},
    "mps2": {"m/s^2": 1.0, "m/s2": 1.0, "g": 9.80665},
    "rad": {"rad": 1.0, "deg": _DEG, "mrad": 1e-3},
    "radps": {"rad/s": 1.0, "deg/s": _DEG, "rpm": 2.0 * math.pi / 60.0},
    "radps2": {"rad/s^2": 1.0, "deg/s^2": _DEG},
    "n": {"N": 1.0, "kN": 1e3},
    "nm": {"N m": 1.0, "Nm": 1.0},
    "hz": {"Hz": 1.0, "kHz": 1e3},
    "kg": {"kg": 1.0, "g": 1e-3},
    "kgm2": {"kg m^2": 1.0, "kg m2": 1.0},
    "bpm": {"bpm": 1.0, "beats/min": 1.0},
    "n_per_m": {"N/m": 1.0, "N/cm": 1e2, "N/mm": 1e3},
    "ns_per_m": {"N s/m": 1.0},
    "nm_per_rad": {"N m/rad": 1.0, "N m/deg": 1.0 / _DEG},
    "nms_per_rad": {"N m s/rad": 1.0, "N m s/deg": 1.0 / _DEG},
    "radps_per_sqrt_s": {"rad/s/sqrt(s)": 1.0, "deg/s/sqrt(s)": _DEG},
    "m_per_ns": {"m/(N s)": 1.0},
}
"""Unit suffix of a key name -> the units its value may be written in, with their SI factor."""

_NUMBER_UNIT = re.compile(
    r"^\s*([-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?)\s*(.+?)\s*$"
)
_SUFFIXES = sorted(SUFFIX_UNITS, key=len, reverse=True)


def _normal(unit: str) -> str:
    return re.sub(r"[\s*·]", "", unit)


_LOOKUP = {s: {_normal(u): f for u, f in units.items()} for s, units in SUFFIX_UNITS.items()}


def suffix_of(name: str) -> str | None:
    """The unit suffix of a key name (``"stiffness_nm_per_rad"`` -> ``"nm_per_rad"``), or None."""
    for suffix in _SUFFIXES:
        if name.endswith("_" + suffix):
            return suffix
    return None


def _one(value: Any, suffix: str) -> Any:
    if not isinstance(value, str):
        return value
    match = _NUMBER_UNIT.match(value)
    if match is None:
        return value
    factor = _LOOKUP[suffix].get(_normal(match.group(2)))
    if factor is None:
        return value  # left for the field's validator to reject (the message lists the units)
    return float(match.group(1)) * factor


def convert(name: str, value: Any) -> Any:
    """``value`` in SI if it is a string (or a list of them) with a unit allowed for ``name``.

    Anything else is returned unchanged, so the field's own validation reports it.
    """
    suffix = suffix_of(name)
    if suffix is None:
        return value
    if isinstance(value, (list, tuple)):
        return type(value)(_one(v, suffix) for v in value)
    return _one(value, suffix)


def units_help(name: str) -> str | None:
    """``"a number [rad/s] or a string with a unit: '90 deg/s' (units: ...)"`` for a key name."""
    suffix = suffix_of(name)
    if suffix is None:
        return None
    units = list(SUFFIX_UNITS[suffix])
    return f"a number in [{units[0]}] or a string with a unit, one of {units}"
