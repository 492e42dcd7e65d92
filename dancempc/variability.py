"""Human variability: distributions in place of fixed numbers, drawn per seed.

In an experiment YAML a human parameter is a plain number (a fixed value) or a distribution::

    human:
      windows:
        - start_s: {dist: uniform, low: 1.0, high: 2.0}
          magnitude_n: {dist: normal, mean: 30.0, std: 5.0, low: 10.0}
          direction: {dist: uniform, low: -0.3, high: 0.3}   # angle from body +x [rad]
          duration_s: 2.0
      leading: {stiffness_n_per_m: {dist: normal, mean: 150, std: 30, low: 50, high: 400}}

Loading moves each distribution into ``ExperimentConfig.variability`` (a dotted key path ->
:class:`Distribution`) and leaves its nominal value (the mean, clipped to the bounds; the middle
of a uniform) in place, so a config with distributions is still a complete, valid experiment.
:func:`resolve` draws every distribution from the experiment's seed and returns a config of fixed
numbers: the same seed gives the same person in every mode (paired comparisons), and each key
draws from a stream of its own (adding a distribution does not change the draws of the others).

A distribution on ``direction`` is one of the direction's angle [rad] from body +x (REP-103,
counter-clockwise positive); the drawn direction is the unit vector at that angle.
"""

from __future__ import annotations

import math
import re
import zlib
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

if TYPE_CHECKING:
    from dancempc.config import ExperimentConfig

__all__ = [
    "ALLOWED",
    "VARIABLE_KEYS",
    "Distribution",
    "draw",
    "extract",
    "is_distribution",
    "resolve",
]

VARIABLE_KEYS = (
    r"human\.windows\.\d+\.(start_s|duration_s|ramp_s|magnitude_n|torque_nm|direction)",
    r"human\.leading\.(stiffness_n_per_m|damping_ns_per_m|force_limit_n|time_shift_s|scale)",
)
"""Regular expressions of the dotted keys that may hold a distribution."""

ALLOWED = (
    "human.windows.N.{start_s, duration_s, ramp_s, magnitude_n, torque_nm, direction} and "
    "human.leading.{stiffness_n_per_m, damping_ns_per_m, force_limit_n, time_shift_s, scale}"
)
"""The keys that may hold a distribution, for error messages."""

_VARIABLE = re.compile("|".join(f"(?:{k})" for k in VARIABLE_KEYS) + "$")
_HUMAN_STREAM = 1
"""Index of the human stream in ``SeedSequence(seed).spawn(2)`` (see ``simulate._streams``)."""


class Distribution(BaseModel):
    """A distribution of one parameter, in that parameter's unit.

    ``normal``: mean and std, truncated to [low, high] when given (resampled, not clipped, so
    there is no point mass at a bound). ``uniform``: low and high, both required.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    dist: Literal["normal", "uniform"] = Field(description="the distribution's family")
    mean: float | None = Field(None, description="normal: mean")
    std: float | None = Field(None, ge=0.0, description="normal: standard deviation")
    low: float | None = Field(None, description="lower bound (uniform: required)")
    high: float | None = Field(None, description="upper bound (uniform: required)")
    negated: bool = Field(
        False,
        description="draw -X instead of X (the same realisation per seed, sign flipped; mean, "
        "std, low and high describe X): the mirror image of an angle or a torque "
        "(dancempc.symmetry.mirrored)",
    )

    @model_validator(mode="after")
    def _check(self) -> Distribution:
        if self.dist == "normal":
            if self.mean is None or self.std is None:
                raise ValueError("a normal distribution needs 'mean' and 'std'")
        else:
            if self.low is None or self.high is None:
                raise ValueError("a uniform distribution needs 'low' and 'high'")
            if self.mean is not None or self.std is not None:
                raise ValueError("a uniform distribution takes only 'low' and 'high'")
        if self.low is not None and self.high is not None and self.low > self.high:
            raise ValueError(f"low ({self.low}) must not exceed high ({self.high})")
        if (
            self.dist == "normal"
            and self.low is not None
            and self.high is not None
            and self.low == self.high
        ):
            raise ValueError("a normal distribution with low == high is a fixed value; write it")
        return self

    @property
    def nominal(self) -> float:
        """The value the config holds in place: the clipped mean, or a uniform's middle."""
        if self.dist == "uniform":
            assert self.low is not None and self.high is not None
            value = 0.5 * (self.low + self.high)
        else:
            assert self.mean is not None
            lo = -math.inf if self.low is None else self.low
            hi = math.inf if self.high is None else self.high
            value = float(min(max(self.mean, lo), hi))
        return -value if self.negated else value

    def support(self) -> tuple[float, float]:
        """The extreme values a draw can take (a normal without bounds: mean +- 6 std)."""
        if self.dist == "uniform":
            assert self.low is not None and self.high is not None
            lo, hi = self.low, self.high
        else:
            assert self.mean is not None and self.std is not None
            lo = self.mean - 6.0 * self.std if self.low is None else self.low
            hi = self.mean + 6.0 * self.std if self.high is None else self.high
        return (-float(hi), -float(lo)) if self.negated else (float(lo), float(hi))

    def sample(self, rng: np.random.Generator) -> float:
        """One draw (of -X if :attr:`negated`)."""
        value = self._sample(rng)
        return -value if self.negated else value

    def _sample(self, rng: np.random.Generator) -> float:
        """One draw of X."""
        if self.dist == "uniform":
            assert self.low is not None and self.high is not None
            return float(rng.uniform(self.low, self.high))
        assert self.mean is not None and self.std is not None
        if self.std == 0.0:
            lo = -math.inf if self.low is None else self.low
            hi = math.inf if self.high is None else self.high
            return float(min(max(self.mean, lo), hi))
        lo = -math.inf if self.low is None else self.low
        hi = math.inf if self.high is None else self.high
        for _ in range(10_000):
            value = float(rng.normal(self.mean, self.std))
            if lo <= value <= hi:
                return value
        # The bounds hold almost none of the mass: fall back to a uniform draw within them.
        return float(rng.uniform(lo, hi))


def is_distribution(value: Any) -> bool:
    """True for a YAML mapping that describes a distribution (it has a ``dist`` key)."""
    return isinstance(value, dict) and "dist" in value


def _walk(node: Any, prefix: str) -> list[tuple[str, Any]]:
    found: list[tuple[str, Any]] = []
    if is_distribution(node):
        return [(prefix, node)]
    if isinstance(node, dict):
        for key, child in node.items():
            found += _walk(child, f"{prefix}.{key}" if prefix else str(key))
    elif isinstance(node, list):
        for i, child in enumerate(node):
            found += _walk(child, f"{prefix}.{i}")
    return found


def _in_place(key: str, value: float) -> Any:
    """The config value that stands for ``value`` at ``key`` (a direction is an angle)."""
    if key.endswith(".direction"):
        return [math.cos(value), math.sin(value)]
    return value


def extract(data: Any) -> tuple[Any, dict[str, Any], list[tuple[str, Any, str]]]:
    """Move inline distributions out of a raw config mapping.

    Returns the mapping with nominal values in place, the ``{key: raw distribution}`` found (merged
    with any ``variability`` section already present) and the problems (key, value, what is
    allowed) of distributions at keys that may not vary.
    """
    if not isinstance(data, dict):
        return data, {}, []
    found = _walk({k: v for k, v in data.items() if k != "variability"}, "")
    if not found:
        return data, dict(data.get("variability") or {}), []
    from dancempc.config import set_path  # noqa: PLC0415 - config imports this module

    problems: list[tuple[str, Any, str]] = []
    copied = _deep_copy(data)
    variability = dict(copied.get("variability") or {})
    for key, raw in found:
        if not _VARIABLE.match(key):
            problems.append(
                (
                    key,
                    raw,
                    f"a fixed value (distributions are allowed at {ALLOWED})",
                )
            )
            continue
        try:
            nominal = Distribution.model_validate(raw).nominal
        except ValueError:
            nominal = 0.0  # reported when the variability section is validated
        set_path(copied, key, _in_place(key, nominal))
        variability[key] = raw
    copied["variability"] = variability
    return copied, variability, problems


def _deep_copy(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _deep_copy(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_deep_copy(v) for v in node]
    return node


def check_keys(variability: dict[str, Distribution]) -> list[tuple[str, Any, str]]:
    """Problems of a ``variability`` section: keys that may not vary."""
    return [
        (f"variability.{key}", key, f"one of {ALLOWED}")
        for key in variability
        if not _VARIABLE.match(key)
    ]


def _rng(seed: int, key: str) -> np.random.Generator:
    """The stream of one key: the human stream of ``seed``, split by the key's name."""
    sequence = np.random.SeedSequence(seed, spawn_key=(_HUMAN_STREAM, zlib.crc32(key.encode())))
    return np.random.default_rng(sequence)


def draw(config: ExperimentConfig, seed: int | None = None) -> dict[str, float]:
    """One draw of every distribution, ``{key: value}`` (a direction as its angle [rad])."""
    s = config.seed if seed is None else seed
    return {key: d.sample(_rng(s, key)) for key, d in sorted(config.variability.items())}


def resolve(config: ExperimentConfig, seed: int | None = None) -> ExperimentConfig:
    """The config with every distribution replaced by its draw for ``seed`` (default: its own).

    A config without distributions is returned unchanged.

    Raises
    ------
    ConfigError
        If a drawn value is not allowed at its key (bound the distribution with low/high).
    """
    if not config.variability:
        return config
    values = draw(config, seed)
    updates: dict[str, Any] = {k: _in_place(k, v) for k, v in values.items()}
    updates["variability"] = {}
    return config.with_updates(updates)


def support_problems(config: ExperimentConfig) -> list[tuple[str, Any, str]]:
    """Problems of distributions whose extreme values the config would reject."""
    from dancempc.errors import ConfigError  # noqa: PLC0415

    problems: list[tuple[str, Any, str]] = []
    for key, d in config.variability.items():
        for value in d.support():
            try:
                config.with_updates({key: _in_place(key, value), "variability": {}})
            except ConfigError as error:
                why = "; ".join(f"{k}: {m}" for k, _, m in error.problems)
                problems.append(
                    (
                        f"variability.{key}",
                        value,
                        f"a distribution whose every draw is allowed ({why}); "
                        "bound it with low/high",
                    )
                )
                break
    return problems
