"""The tuning spec (``TUNE.yaml``): its pydantic models and :func:`load_spec`.

A spec names one or more base experiments, a search space of dotted config key paths, an objective
(a weighted sum of metrics, or several metrics for a Pareto front), constraints on metrics, the
trial count, the sampler and a seed. Objectives and constraints may use any metric of the registry
:data:`dancempc.metrics.METRICS`.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from dancempc import config as cfg
from dancempc import metrics
from dancempc.errors import ConfigError, ProblemsError
from dancempc.modes import CorrectorMode, reads

if TYPE_CHECKING:
    import optuna

__all__ = [
    "METRIC_NAMES",
    "Constraint",
    "ExperimentRef",
    "ObjectiveSpec",
    "ParamSpec",
    "SamplerSpec",
    "TuneSpec",
    "TuneSpecError",
    "load_spec",
    "mode_specs",
]

METRIC_NAMES = metrics.METRIC_NAMES
"""Metric names an objective or a constraint may use (the registry in :mod:`dancempc.metrics`)."""

_STUDY_NAME = r"^[A-Za-z0-9_.-]+$"


class TuneSpecError(ProblemsError):
    """A tuning spec is invalid (see :class:`~dancempc.errors.ProblemsError`)."""

    what = "tuning spec"


# ----------------------------------------------------------------------------------- the spec


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ParamSpec(_Model):
    """One search dimension: ``float``, ``int``, ``log`` (= float on a log scale), ``categorical``.

    ``grid`` lists the values the grid sampler visits; without it, ``categorical`` visits its
    choices, ``int`` every ``step``, ``float`` every ``step`` from ``low`` to ``high``.
    """

    type: Literal["float", "int", "log", "categorical"]
    low: float | None = None
    high: float | None = None
    step: Annotated[float, Field(gt=0.0)] | None = None
    log: bool = False
    choices: list[Any] | None = None
    grid: list[Any] | None = Field(None, min_length=1)

    @model_validator(mode="after")
    def _check(self) -> ParamSpec:
        if self.type == "categorical":
            if not self.choices:
                raise ValueError("a categorical parameter needs a non-empty 'choices' list")
            if self.low is not None or self.high is not None or self.step is not None or self.log:
                raise ValueError("a categorical parameter takes only 'choices' (and 'grid')")
            for choice in self.choices:
                if choice is not None and not isinstance(choice, (bool, int, float, str)):
                    raise ValueError("choices must be numbers, strings, booleans or null")
            return self
        if self.choices is not None:
            raise ValueError(f"'choices' belongs to categorical parameters, not {self.type}")
        if self.low is None or self.high is None:
            raise ValueError(f"a {self.type} parameter needs 'low' and 'high'")
        if self.low > self.high:
            raise ValueError(f"low ({self.low}) must be <= high ({self.high})")
        if self.is_log:
            if self.low <= 0.0:
                raise ValueError("a log-scale parameter needs low > 0")
            if self.step is not None:
                raise ValueError("a log-scale parameter cannot have a step")
        if self.type == "int":
            for name in ("low", "high", "step"):
                value = getattr(self, name)
                if value is not None and value != int(value):
                    raise ValueError(f"an int parameter needs an integer '{name}'")
        return self

    @property
    def is_log(self) -> bool:
        """True on a log scale."""
        return self.type == "log" or self.log

    def distribution(self) -> optuna.distributions.BaseDistribution:
        """The Optuna distribution of this dimension."""
        from optuna import distributions as d

        if self.type == "categorical":
            assert self.choices is not None
            return d.CategoricalDistribution(self.choices)
        assert self.low is not None and self.high is not None
        if self.type == "int":
            step = int(self.step) if self.step is not None else 1
            return d.IntDistribution(int(self.low), int(self.high), log=self.is_log, step=step)
        return d.FloatDistribution(self.low, self.high, log=self.is_log, step=self.step)

    def grid_values(self) -> list[Any] | None:
        """The values the grid sampler visits, or None if this dimension has no grid."""
        if self.grid is not None:
            return list(self.grid)
        if self.type == "categorical":
            return list(self.choices or [])
        assert self.low is not None and self.high is not None
        if self.type == "int" and not self.is_log:
            step = int(self.step) if self.step is not None else 1
            return list(range(int(self.low), int(self.high) + 1, step))
        if self.step is not None:
            n = int(math.floor((self.high - self.low) / self.step + 1e-9))
            return [self.low + i * self.step for i in range(n + 1)]
        return None

    def values_to_check(self) -> list[Any]:
        """Values validated against the experiment before any trial runs (ends and choices)."""
        if self.type == "categorical":
            return list(self.choices or [])
        values: list[Any] = [self.low, self.high] + list(self.grid or [])
        return [int(v) for v in values] if self.type == "int" else values


class ExperimentRef(_Model):
    """A base experiment: its YAML path (relative to the spec file), weight and fixed updates."""

    path: str
    weight: Annotated[float, Field(gt=0.0)] = 1.0
    set: dict[str, Any] = Field(default_factory=dict, description="dotted-key updates")


def _experiment_ref(value: Any) -> Any:
    return {"path": value} if isinstance(value, str) else value


class ObjectiveSpec(_Model):
    """``minimize: {metric: weight}`` (weighted sum) or ``pareto: {metric: minimize|maximize}``.

    Each metric is first averaged over the experiments with their weights.
    """

    minimize: dict[str, float] | None = None
    pareto: dict[str, Literal["minimize", "maximize"]] | None = None

    @model_validator(mode="after")
    def _check(self) -> ObjectiveSpec:
        if (self.minimize is None) == (self.pareto is None):
            raise ValueError("give exactly one of 'minimize' (weighted sum) or 'pareto'")
        terms = self.minimize if self.minimize is not None else self.pareto
        assert terms is not None
        if not terms:
            raise ValueError("the objective needs at least one metric")
        if self.pareto is not None and len(self.pareto) < 2:
            raise ValueError("a Pareto objective needs at least two metrics (else use minimize)")
        unknown = [m for m in terms if m not in METRIC_NAMES]
        if unknown:
            raise ValueError(f"unknown metric(s) {unknown}; known: {list(METRIC_NAMES)}")
        return self

    @property
    def metrics(self) -> list[str]:
        """The metrics the objective reads."""
        return list(self.minimize or self.pareto or {})

    @property
    def directions(self) -> list[Literal["minimize", "maximize"]]:
        """Optuna study directions."""
        if self.pareto is not None:
            return list(self.pareto.values())
        return ["minimize"]

    @property
    def names(self) -> list[str]:
        """One name per objective value."""
        return list(self.pareto) if self.pareto is not None else ["objective"]


_CONSTRAINT_RE = re.compile(
    r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==)\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$"
)


def _constraint(value: Any) -> Any:
    if isinstance(value, str):
        match = _CONSTRAINT_RE.match(value)
        if not match:
            raise ValueError("a constraint reads 'metric <= number', '>=' or '=='")
        return {"metric": match.group(1), "op": match.group(2), "bound": float(match.group(3))}
    return value


class Constraint(_Model):
    """``metric op bound``; it must hold on every experiment."""

    metric: str
    op: Literal["<=", ">=", "=="]
    bound: float

    @model_validator(mode="after")
    def _check(self) -> Constraint:
        if self.metric not in METRIC_NAMES:
            raise ValueError(f"unknown metric {self.metric!r}; known: {list(METRIC_NAMES)}")
        return self

    def violation(self, value: float) -> float:
        """Optuna's convention: <= 0 when satisfied, the amount of violation otherwise."""
        if self.op == "<=":
            return value - self.bound
        if self.op == ">=":
            return self.bound - value
        return abs(value - self.bound)

    def __str__(self) -> str:
        return f"{self.metric} {self.op} {self.bound:g}"


class SamplerSpec(_Model):
    """Which Optuna sampler proposes the trials."""

    kind: Literal["tpe", "random", "grid"] = "tpe"
    n_startup_trials: Annotated[int, Field(ge=0)] = Field(
        default=10, description="tpe: random trials before the model is used"
    )
    multivariate: bool = Field(default=True, description="tpe: model the parameters jointly")


def _sampler(value: Any) -> Any:
    return {"kind": value} if isinstance(value, str) else value


class TuneSpec(_Model):
    """A tuning spec (``TUNE.yaml``)."""

    name: str = Field(pattern=_STUDY_NAME, description="the study name in the storage")
    description: str = ""
    experiments: list[Annotated[ExperimentRef, BeforeValidator(_experiment_ref)]] = Field(
        min_length=1
    )
    set: dict[str, Any] = Field(
        default_factory=dict, description="dotted-key updates applied to every experiment"
    )
    search: dict[str, ParamSpec] = Field(min_length=1)
    objective: ObjectiveSpec
    constraints: list[Annotated[Constraint, BeforeValidator(_constraint)]] = Field(
        default_factory=list
    )
    n_trials: Annotated[int, Field(ge=1)]
    sampler: Annotated[SamplerSpec, BeforeValidator(_sampler)] = SamplerSpec()
    seed: Annotated[int, Field(ge=0)] = 0
    include_base: bool = Field(
        True, description="enqueue the base experiment's own values as the first trial"
    )
    figures: bool = True
    modes: list[CorrectorMode] | None = Field(
        None,
        min_length=1,
        description="tune once per corrector mode (a study '<name>.<mode>' each, in <out>/<mode>/),"
        " each with the search keys that mode reads: a fair comparison tunes the shared intent"
        " parameters for every mode it compares",
    )
    base_dir: str | None = Field(None, description="set on load: the spec file's folder")

    @model_validator(mode="after")
    def _modes(self) -> TuneSpec:
        if self.modes is None:
            return self
        if len(set(self.modes)) != len(self.modes):
            raise ValueError(f"'modes' lists a mode twice: {self.modes}")
        if "corrector.mode" in self.set or "corrector.mode" in self.search:
            raise ValueError("'modes' sets corrector.mode itself: remove it from 'set'/'search'")
        for ref in self.experiments:
            if "corrector.mode" in ref.set:
                raise ValueError(
                    "'modes' sets corrector.mode itself: remove it from the experiments' 'set'"
                )
        for mode in self.modes:
            if not any(reads(mode, key) for key in self.search):
                raise ValueError(
                    f"mode {mode!r} reads none of the search keys {sorted(self.search)}"
                )
        return self

    @model_validator(mode="after")
    def _grid(self) -> TuneSpec:
        if self.sampler.kind == "grid":
            missing = [k for k, p in self.search.items() if p.grid_values() is None]
            if missing:
                raise ValueError(
                    f"the grid sampler needs 'grid' values or a 'step' for {missing} "
                    "(continuous or log-scale dimensions)"
                )
        return self


def mode_specs(spec: TuneSpec) -> list[tuple[str | None, TuneSpec]]:
    """The studies a spec asks for: ``[(None, spec)]``, or one spec per entry of ``modes``.

    A mode's spec is named ``<name>.<mode>``, sets ``corrector.mode`` and searches only the keys
    that mode reads (:func:`dancempc.modes.reads`: the shared intent, estimator and safety keys,
    and its own corrector's), so each mode is tuned on the same scenarios, objective, constraints,
    trial count and seed.
    """
    if spec.modes is None:
        return [(None, spec)]
    return [
        (
            mode,
            spec.model_copy(
                update={
                    "name": f"{spec.name}.{mode}",
                    "set": {**spec.set, "corrector.mode": mode},
                    "search": {k: v for k, v in spec.search.items() if reads(mode, k)},
                    "modes": None,
                }
            ),
        )
        for mode in spec.modes
    ]


def load_spec(path: str | Path, overrides: dict[str, Any] | None = None) -> TuneSpec:
    """Load and validate a tuning spec; experiment paths resolve against the spec's folder.

    ``overrides`` (``dancempc tune --set KEY=VALUE``) are added to the spec's ``set:`` (and win
    over it): every experiment of every trial gets them, and the study records them.

    Raises
    ------
    TuneSpecError
        Naming each bad key of the spec.
    """
    path = Path(path)
    try:
        data = cfg.read_yaml(path)
    except ConfigError as error:
        raise TuneSpecError(error.problems, str(path)) from None
    if not isinstance(data, dict):
        raise TuneSpecError([("(top level)", type(data).__name__, "a mapping")], str(path))
    data = {**data, "base_dir": str(path.resolve().parent)}
    if overrides:
        given = data.get("set") or {}
        if not isinstance(given, dict):
            raise TuneSpecError([("set", given, "a mapping of dotted keys")], str(path))
        data["set"] = {**given, **overrides}
    try:
        return TuneSpec.model_validate(data)
    except ValidationError as error:
        problems = []
        for item in error.errors():
            key = ".".join(str(p) for p in item["loc"]) or "(top level)"
            message = item["msg"]
            if item["type"] == "extra_forbidden":
                message = "unknown key (not part of the tuning spec; check the spelling)"
            problems.append((key, item.get("input"), message))
        raise TuneSpecError(problems, str(path)) from None
