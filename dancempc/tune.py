"""Parameter search over a YAML search space: ``dancempc tune TUNE.yaml``, built on Optuna.

A tuning spec names one or more base experiments, a search space of dotted config key paths, an
objective (a weighted sum of metrics, or several metrics for a Pareto front), constraints on
metrics, the trial count, the sampler and a seed. The study lives in an Optuna relational storage:
an SQLite file in the output directory by default, or any SQLAlchemy URL (PostgreSQL, MySQL), so
processes on one or many machines can work on one study.

Trial bookkeeping (what makes a kill and a re-run safe):

- A trial *counts* when it is COMPLETE or PRUNED (PRUNED = its configuration is invalid or its
  simulation raised a :class:`~dancempc.errors.DanceMpcError`; it is a finished, infeasible
  point). FAIL trials never count.
- The target is the study's total. Each worker runs one trial at a time; when a new trial is
  created it looks at the trials numbered before it: if at least ``target`` of them are WAITING,
  RUNNING, COMPLETE or PRUNED, the new trial is surplus, is marked FAIL at once (user attribute
  ``surplus``) and the worker stops. States only move WAITING -> RUNNING -> finished, so no more
  than ``target`` trials ever count, whatever the number of workers.
- A worker waits instead of starting a trial when the running ones would reach the target; it
  leaves when the study has ``target`` counted trials.
- A trial left RUNNING by a process that died is marked FAIL and its parameters re-enqueued: at
  once when the process ran on this machine (the trial records host, boot id, pid and process
  start time), otherwise by Optuna's heartbeat after :data:`GRACE_PERIOD_S`.
- SIGTERM and Ctrl-C fail the running trial (user attribute ``interrupted``), re-enqueue its
  parameters and stop; re-running the same command resumes.

Constraints: with the TPE sampler they go to Optuna's ``constraints_func`` (constrained TPE); the
random and grid samplers do not look at objective values, so there the constraints only decide
which trials may be chosen as best. In every case the best trial is the best *feasible* one
(every constraint value <= 0); no penalty is added to the objective.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import logging
import math
import os
import re
import signal
import socket
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

from dancempc import config as cfg
from dancempc import metrics, rundir
from dancempc.errors import ConfigError, DanceMpcError, ProblemsError

if TYPE_CHECKING:
    import optuna

    from dancempc.config import ExperimentConfig

__all__ = [
    "COUNTED_STATES",
    "METRIC_NAMES",
    "Constraint",
    "ExperimentRef",
    "ObjectiveSpec",
    "ParamSpec",
    "SamplerSpec",
    "TuneProblem",
    "TuneResult",
    "TuneSpec",
    "TuneSpecError",
    "TuneStorageError",
    "count_trials",
    "load_spec",
    "prepare",
    "run_tune",
]

log = logging.getLogger(__name__)

METRIC_NAMES = metrics.METRIC_NAMES
"""Metric names an objective or a constraint may use (the registry in :mod:`dancempc.metrics`)."""

HEARTBEAT_INTERVAL_S = 5
"""How often a running trial records a heartbeat in the storage [s]."""
GRACE_PERIOD_S = 60
"""A RUNNING trial of another machine without a heartbeat for this long is failed [s]."""
POLL_S = 0.5
"""How often an idle worker or the parent of local workers looks at the storage [s]."""
MAX_RETRY = 2
"""How often the parameters of a killed trial are re-enqueued."""

_STUDY_NAME = r"^[A-Za-z0-9_.-]+$"


class TuneSpecError(ProblemsError):
    """A tuning spec is invalid (see :class:`~dancempc.errors.ProblemsError`)."""

    what = "tuning spec"


class TuneStorageError(DanceMpcError, RuntimeError):
    """The study storage cannot be opened or holds an incompatible study."""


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
    base_dir: str | None = Field(None, description="set on load: the spec file's folder")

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


def load_spec(path: str | Path) -> TuneSpec:
    """Load and validate a tuning spec; experiment paths resolve against the spec's folder.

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


# ------------------------------------------------------------------------------- the problem


@dataclass(frozen=True)
class TuneProblem:
    """A validated spec with its base experiments loaded and its search keys checked."""

    spec: TuneSpec
    source: str
    names: list[str]
    weights: list[float]
    experiments: list[ExperimentConfig]
    base_params: dict[str, Any]
    sources: list[Any] = field(default_factory=list)
    """The experiment files' own YAML data (what the fingerprint hashes)."""

    @property
    def distributions(self) -> dict[str, optuna.distributions.BaseDistribution]:
        """One Optuna distribution per search key."""
        return {key: p.distribution() for key, p in self.spec.search.items()}

    def configs(self, params: dict[str, Any]) -> list[ExperimentConfig]:
        """The experiments with ``params`` applied (raises ConfigError if invalid)."""
        return [e.with_updates(params) for e in self.experiments]

    def fingerprint(self) -> str:
        """A hash of what defines the study: experiments, search space, objective, constraints.

        It hashes the experiment files' own YAML and the spec's updates, not the resolved
        configs, so a new config field with a default does not orphan a running study.
        """
        payload = {
            "experiments": [
                {"yaml": data, "set": ref.set, "weight": ref.weight}
                for data, ref in zip(self.sources, self.spec.experiments, strict=True)
            ],
            "set": self.spec.set,
            "search": {k: p.model_dump(mode="json") for k, p in self.spec.search.items()},
            "objective": self.spec.objective.model_dump(mode="json"),
            "constraints": [str(c) for c in self.spec.constraints],
        }
        text = json.dumps(payload, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def prepare(spec: TuneSpec, source: str = "tuning spec") -> TuneProblem:
    """Load the base experiments and check every search key against them, before any trial.

    Raises
    ------
    TuneSpecError
        If an experiment cannot be loaded, an update is invalid, a search key does not exist in
        an experiment, or a search range's end or a choice is not a valid value of its key.
    """
    base = Path(spec.base_dir) if spec.base_dir else Path.cwd()
    experiments: list[ExperimentConfig] = []
    names: list[str] = []
    sources: list[Any] = []
    for i, ref in enumerate(spec.experiments):
        path = (Path(ref.path) if Path(ref.path).is_absolute() else base / ref.path).resolve()
        try:
            experiment = cfg.load(path)
        except ConfigError as error:
            raise TuneSpecError(
                [(f"experiments.{i}.path", ref.path, f"a valid experiment: {error}")], source
            ) from None
        sources.append(cfg.read_yaml(path))
        updates = {**spec.set, **ref.set}
        data = experiment.model_dump(mode="python")
        for key in updates:
            try:
                _value_at(data, key)
            except ConfigError as error:
                where = "set" if key in spec.set and key not in ref.set else f"experiments.{i}.set"
                raise TuneSpecError(
                    [(f"{where}.{key}", updates[key], _missing(error, experiment.name, path))],
                    source,
                ) from None
        try:
            experiment = experiment.with_updates(updates) if updates else experiment
        except ConfigError as error:
            raise TuneSpecError(
                [(f"experiments.{i}.set", updates, f"valid updates of {path}: {error}")], source
            ) from None
        if experiment.name in names:
            raise TuneSpecError(
                [
                    (
                        f"experiments.{i}.path",
                        ref.path,
                        f"a second experiment named {experiment.name}",
                    )
                ],
                source,
            )
        names.append(experiment.name)
        experiments.append(experiment)

    base_params: dict[str, Any] = {}
    problems: list[tuple[str, Any, str]] = []
    for key, param in spec.search.items():
        for experiment, ref in zip(experiments, spec.experiments, strict=True):
            data = experiment.model_dump(mode="python")
            try:
                value = _value_at(data, key)
            except ConfigError as error:
                problems.append((f"search.{key}", key, _missing(error, experiment.name, ref.path)))
                break
            if isinstance(value, (dict, list, tuple)):
                problems.append(
                    (
                        f"search.{key}",
                        key,
                        f"a single value, but it is a section of {experiment.name}",
                    )
                )
                break
            base_params.setdefault(key, value)
            for candidate in param.values_to_check():
                try:
                    experiment.with_updates({key: candidate})
                except ConfigError as error:
                    if key not in error.keys:
                        # A rule across fields (e.g. off_force_n <= on_force_n): valid or not
                        # depends on the other sampled values; such trials are pruned.
                        continue
                    problems.append(
                        (
                            f"search.{key}",
                            candidate,
                            f"a valid value for {experiment.name}: "
                            + "; ".join(a for _, _, a in error.problems),
                        )
                    )
                    break
    if problems:
        raise TuneSpecError(problems, source)
    return TuneProblem(
        spec=spec,
        source=source,
        names=names,
        weights=[ref.weight for ref in spec.experiments],
        experiments=experiments,
        base_params=base_params,
        sources=sources,
    )


def _value_at(data: dict[str, Any], key: str) -> Any:
    """The value at a dotted key (None allowed, e.g. an unset ``duration_s``).

    Raises
    ------
    ConfigError
        Naming the first part of ``key`` that does not exist.
    """
    parent_key, _, last = key.rpartition(".")
    parent = cfg.get_path(data, parent_key) if parent_key else data
    if isinstance(parent, list):
        return cfg.get_path(data, key)
    if isinstance(parent, dict) and last in parent:
        return parent[last]
    raise ConfigError([(key, None, "no such key in the experiment configuration")])


def _missing(error: ConfigError, name: str, path: Any) -> str:
    where = error.keys[0] if error.keys else "?"
    return f"no such key in experiment {name} ({path}): '{where}' does not exist"


# ------------------------------------------------------------------------------- evaluation


@dataclass
class Evaluation:
    """The metrics of one parameter set on every experiment, and what the study records."""

    metrics: dict[str, dict[str, float]]
    values: list[float]
    constraints: list[float]

    @property
    def feasible(self) -> bool:
        """Every constraint holds."""
        return all(c <= 0.0 for c in self.constraints)


def evaluate(problem: TuneProblem, params: dict[str, Any]) -> Evaluation:
    """Run every experiment with ``params`` and compute the objective and constraint values.

    Raises
    ------
    ConfigError
        If ``params`` make an experiment invalid.
    """
    from dancempc import metrics, simulate

    results: dict[str, dict[str, float]] = {}
    for name, experiment in zip(problem.names, problem.configs(params), strict=True):
        values = metrics.compute(simulate.run(experiment))
        results[name] = {k: float(v) for k, v in values.items() if isinstance(v, (int, float))}
    return score(problem, results)


def score(problem: TuneProblem, results: dict[str, dict[str, float]]) -> Evaluation:
    """Objective and constraint values from per-experiment metrics."""
    spec = problem.spec

    def mean(metric: str) -> float:
        total = sum(
            w * results[n][metric] for n, w in zip(problem.names, problem.weights, strict=True)
        )
        return total / sum(problem.weights)

    objective = spec.objective
    if objective.minimize is not None:
        values = [sum(w * mean(m) for m, w in objective.minimize.items())]
    else:
        values = [mean(m) for m in objective.metrics]
    constraints = [
        max(c.violation(results[n][c.metric]) for n in problem.names) for c in spec.constraints
    ]
    return Evaluation(metrics=results, values=values, constraints=constraints)


# ------------------------------------------------------------------------------- the storage


def default_storage(out_dir: Path) -> str:
    """``sqlite:///<out_dir>/study.db``."""
    return f"sqlite:///{(out_dir / 'study.db').resolve()}"


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """An Optuna RDB storage with heartbeats; SQLite waits for its lock instead of failing."""
    import optuna
    from optuna.storages import RDBStorage

    url = _with_driver(url)
    engine_kwargs: dict[str, Any] = {}
    if url.startswith("sqlite"):
        engine_kwargs["connect_args"] = {"timeout": 120}
    else:
        engine_kwargs["pool_pre_ping"] = True
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return RDBStorage(
                url,
                engine_kwargs=engine_kwargs,
                heartbeat_interval=HEARTBEAT_INTERVAL_S,
                grace_period=GRACE_PERIOD_S,
                **_stale_callback_kwargs(),
            )
    except Exception as error:  # sqlalchemy raises many kinds: bad URL, driver, connection
        raise TuneStorageError(f"cannot open the study storage {_redact(url)}: {error}") from None


def _retry_callback() -> Callable[[optuna.Study, optuna.trial.FrozenTrial], None]:
    """Optuna's callback that re-enqueues a dead trial's parameters as a WAITING trial."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # experimental in optuna 4.9+, deprecated alias before
        try:
            from optuna.storages import RetryHeartbeatStaleTrialCallback  # optuna >= 4.9
        except ImportError:
            from optuna.storages import RetryFailedTrialCallback

            return RetryFailedTrialCallback(max_retry=MAX_RETRY)
        return RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)


def _stale_callback_kwargs() -> dict[str, Any]:
    callback = _retry_callback()
    if type(callback).__name__ == "RetryHeartbeatStaleTrialCallback":
        return {"heartbeat_stale_trial_callback": callback}
    return {"failed_trial_callback": callback}


def _with_driver(url: str) -> str:
    """``postgresql://`` means psycopg 3 to SQLAlchemy 2.1; use psycopg2 when only it exists."""
    if not url.startswith(("postgresql://", "postgres://")):
        return url
    import importlib.util

    if importlib.util.find_spec("psycopg") is None and importlib.util.find_spec("psycopg2"):
        return "postgresql+psycopg2://" + url.split("://", 1)[1]
    return url


def _redact(url: str) -> str:
    return re.sub(r"//([^:/@]+):[^@]*@", r"//\1:***@", url)


COUNTED_STATES = ("COMPLETE", "PRUNED")
"""Trial states that count towards the study's total."""


def count_trials(study: optuna.Study) -> dict[str, int]:
    """Number of trials per state name, plus ``counted`` (COMPLETE + PRUNED)."""
    counts: dict[str, int] = {}
    for trial in study.get_trials(deepcopy=False):
        counts[trial.state.name] = counts.get(trial.state.name, 0) + 1
    counts["counted"] = sum(counts.get(s, 0) for s in COUNTED_STATES)
    return counts


def _make_sampler(
    problem: TuneProblem, worker: int, n_existing: int
) -> optuna.samplers.BaseSampler:
    import numpy as np
    import optuna

    spec = problem.spec
    # A different seed per worker and per resumption, so parallel or resumed workers do not
    # propose the same sequence again; a fresh single-worker study is reproducible.
    seed = int(np.random.SeedSequence([spec.seed, worker, n_existing]).generate_state(1)[0])
    kind = spec.sampler.kind
    if kind == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if kind == "grid":
        space = {k: p.grid_values() for k, p in spec.search.items()}
        return optuna.samplers.GridSampler(space, seed=seed)  # type: ignore[arg-type]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(
            seed=seed,
            n_startup_trials=spec.sampler.n_startup_trials,
            multivariate=spec.sampler.multivariate,
            constraints_func=_constraints_of
            if spec.constraints and not _set_constraint()
            else None,
        )


def _set_constraint() -> bool:
    """Optuna >= 5 records constraints per trial (``Trial.set_constraint``); before, a callback."""
    import optuna

    return hasattr(optuna.trial.Trial, "set_constraint")


def _record_constraints(trial: optuna.Trial, problem: TuneProblem, values: list[float]) -> None:
    """Store constraint values (<= 0 feasible) where this Optuna's samplers look for them."""
    trial.set_user_attr("constraints", list(values) or [0.0])
    if _set_constraint():
        for constraint, value in zip(problem.spec.constraints, values, strict=True):
            trial.set_constraint(str(constraint), value)


def _constraints_of(trial: optuna.trial.FrozenTrial) -> Sequence[float]:
    return list(trial.user_attrs.get("constraints", [1.0]))


def open_study(
    problem: TuneProblem, storage: optuna.storages.RDBStorage, worker: int = 0
) -> optuna.Study:
    """Create or load the study; refuse one that was created from a different spec."""
    import optuna

    spec = problem.spec
    probe = optuna.create_study(
        study_name=spec.name,
        storage=storage,
        directions=spec.objective.directions,
        load_if_exists=True,
    )
    existing = probe.user_attrs.get("fingerprint")
    fingerprint = problem.fingerprint()
    if existing is None:
        probe.set_user_attr("fingerprint", fingerprint)
        probe.set_user_attr("objective_names", spec.objective.names)
    elif existing != fingerprint:
        raise TuneStorageError(
            f"study {spec.name!r} in this storage was created from a different spec "
            "(experiments, search space, objective or constraints changed); "
            "use another --out or --storage, or rename the study ('name:')"
        )
    if [d.name.lower() for d in probe.directions] != spec.objective.directions:
        raise TuneStorageError(f"study {spec.name!r} has other objective directions")
    n_existing = len(probe.get_trials(deepcopy=False))
    return optuna.load_study(
        study_name=spec.name,
        storage=storage,
        sampler=_make_sampler(problem, worker, n_existing),
    )


# -------------------------------------------------------------------------- worker processes


def _proc_start_ticks(pid: int) -> int | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def _boot_id() -> str:
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return ""


def _identity() -> dict[str, Any]:
    pid = os.getpid()
    return {
        "host": socket.gethostname(),
        "boot": _boot_id(),
        "pid": pid,
        "start": _proc_start_ticks(pid),
    }


def _is_dead_local(worker: Any) -> bool:
    """True if ``worker`` (a trial's identity) ran on this machine and its process is gone."""
    if not isinstance(worker, dict) or worker.get("host") != socket.gethostname():
        return False
    if worker.get("boot") != _boot_id():
        return False
    pid = int(worker.get("pid", -1))
    if pid == os.getpid():
        return False
    if Path("/proc").is_dir():
        return _proc_start_ticks(pid) != worker.get("start")
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def fail_dead_trials(study: optuna.Study) -> list[int]:
    """Mark FAIL the RUNNING trials whose process on this machine is gone; re-enqueue them.

    Trials of other machines are left to Optuna's heartbeat. Returns the failed trial numbers.
    """
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.trial import TrialState

    storage = study._storage
    failed = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = trial.user_attrs.get("worker")
        if not isinstance(worker, dict) or not _is_dead_local(worker):
            continue
        try:
            storage.set_trial_user_attr(
                trial._trial_id, "interrupted", f"worker process {worker['pid']} died"
            )
            if storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL):
                failed.append(trial.number)
                frozen = storage.get_trial(trial._trial_id)
                _retry_callback()(study, frozen)
        except UpdateFinishedTrialError:
            continue  # another process got there first
    if failed:
        log.warning("marked trials %s FAIL: their worker process died; re-enqueued", failed)
    return failed


class _SurplusTrialError(Exception):
    """The trial would exceed the study's total; it is failed and not run."""


class _Interrupted(KeyboardInterrupt):
    """SIGTERM, turned into an exception so the running trial is failed cleanly."""


def _raise_interrupted(signum: int, frame: Any) -> None:
    """Raise once; later SIGTERM/SIGINT are ignored so the clean-up (fail, re-enqueue) finishes."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise _Interrupted(f"signal {signum}")


def _suggest(trial: optuna.Trial, key: str, param: ParamSpec) -> Any:
    if param.type == "categorical":
        return trial.suggest_categorical(key, param.choices)  # type: ignore[arg-type]
    assert param.low is not None and param.high is not None
    if param.type == "int":
        step = int(param.step) if param.step is not None else 1
        return trial.suggest_int(key, int(param.low), int(param.high), step=step, log=param.is_log)
    return trial.suggest_float(key, param.low, param.high, step=param.step, log=param.is_log)


def _objective(
    problem: TuneProblem, target: int
) -> tuple[Callable[[optuna.Trial], Any], dict[str, Any]]:
    """The objective, and a dict naming the trial it runs (``number``, ``surplus``)."""
    import optuna
    from optuna.trial import TrialState

    ahead_states = (TrialState.WAITING, TrialState.RUNNING, TrialState.COMPLETE, TrialState.PRUNED)
    current: dict[str, Any] = {}

    def objective(trial: optuna.Trial) -> Any:
        current.clear()
        current["number"] = trial.number
        trial.set_user_attr("worker", _identity())
        study = trial.study
        trials = study.get_trials(deepcopy=False, states=ahead_states)
        ahead = sum(1 for t in trials if t.number < trial.number)
        if ahead >= target:
            current["surplus"] = True
            trial.set_user_attr("surplus", True)
            raise _SurplusTrialError(f"trial {trial.number}: the study already has {target}")
        n_constraints = len(problem.spec.constraints)
        params = {key: _suggest(trial, key, p) for key, p in problem.spec.search.items()}
        try:
            evaluation = evaluate(problem, params)
        except ConfigError as error:
            trial.set_user_attr("error", str(error))
            _record_constraints(trial, problem, [1.0] * n_constraints)
            raise optuna.TrialPruned(f"invalid configuration: {error}") from None
        except DanceMpcError as error:
            trial.set_user_attr("error", f"{type(error).__name__}: {error}")
            _record_constraints(trial, problem, [1.0] * n_constraints)
            raise optuna.TrialPruned(f"simulation failed: {error}") from None
        except KeyboardInterrupt as error:
            trial.set_user_attr("interrupted", str(error) or "KeyboardInterrupt")
            raise
        trial.set_user_attr("metrics", evaluation.metrics)
        _record_constraints(trial, problem, evaluation.constraints)
        trial.set_user_attr("feasible", evaluation.feasible)
        bad = [v for v in evaluation.values if not math.isfinite(v)]
        if bad:
            trial.set_user_attr("error", "non-finite objective")
            raise optuna.TrialPruned("non-finite objective value")
        return evaluation.values[0] if len(evaluation.values) == 1 else evaluation.values

    return objective, current


def work(
    problem: TuneProblem,
    storage_url: str,
    target: int,
    worker: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> None:
    """Run trials on the study until it has ``target`` counted trials.

    Raises
    ------
    KeyboardInterrupt
        On Ctrl-C or SIGTERM, after the running trial was failed and re-enqueued.
    """
    import optuna

    storage = open_storage(storage_url)
    study = open_study(problem, storage, worker)
    objective, current = _objective(problem, target)
    try:
        while True:
            fail_dead_trials(study)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                optuna.storages.fail_stale_trials(study)
            counts = count_trials(study)
            if progress is not None:
                progress(counts["counted"], target)
            if counts["counted"] >= target:
                return
            if counts["counted"] + counts.get("RUNNING", 0) >= target and not counts.get("WAITING"):
                time.sleep(POLL_S)  # the last trials run elsewhere; wait for them (or their death)
                continue
            current.clear()
            try:
                study.optimize(objective, n_trials=1, catch=(_SurplusTrialError,))
            except KeyboardInterrupt:
                _retry_interrupted(study, current.get("number"))
                raise
            if current.get("surplus"):
                time.sleep(POLL_S)
    finally:
        storage.engine.dispose()


def _retry_interrupted(study: optuna.Study, number: int | None) -> None:
    """Re-enqueue the parameters of this worker's interrupted trial (now FAIL)."""
    from optuna.trial import TrialState

    if number is None:
        return
    for trial in study.get_trials(deepcopy=False, states=(TrialState.FAIL,)):
        if trial.number == number and not trial.user_attrs.get("surplus"):
            _retry_callback()(study, trial)
            log.warning("trial %d interrupted: FAIL, parameters re-enqueued", number)


def _set_parent_death_signal() -> None:
    """Linux: the worker gets SIGKILL when its parent dies, so a killed tune leaves no orphans."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _child_main(problem: TuneProblem, storage_url: str, target: int, worker: int) -> None:
    _set_parent_death_signal()
    signal.signal(signal.SIGTERM, _raise_interrupted)
    signal.signal(signal.SIGINT, _raise_interrupted)
    try:
        work(problem, storage_url, target, worker)
    except KeyboardInterrupt:
        sys.exit(130)


def _run_workers(
    problem: TuneProblem,
    storage_url: str,
    target: int,
    workers: int,
    progress: Callable[[int, int], None] | None,
) -> None:
    import multiprocessing

    context = multiprocessing.get_context("fork")
    processes = [
        context.Process(target=_child_main, args=(problem, storage_url, target, i), daemon=False)
        for i in range(workers)
    ]
    for process in processes:
        process.start()
    storage = None
    try:
        storage = open_storage(storage_url)
        study = _load(problem, storage)
        while any(p.is_alive() for p in processes):
            if progress is not None:
                progress(count_trials(study)["counted"], target)
            time.sleep(POLL_S)
    except KeyboardInterrupt:
        for process in processes:
            if process.is_alive() and process.pid is not None:
                os.kill(process.pid, signal.SIGTERM)
        for process in processes:
            process.join()
        raise
    finally:
        for process in processes:
            process.join()
        if storage is not None:
            storage.engine.dispose()
    codes = [p.exitcode for p in processes]
    if any(code != 0 for code in codes):
        raise RuntimeError(f"a tuning worker failed (exit codes {codes}); see its log above")


def _load(problem: TuneProblem, storage: optuna.storages.RDBStorage) -> optuna.Study:
    import optuna

    return optuna.load_study(study_name=problem.spec.name, storage=storage)


# --------------------------------------------------------------------------------- results


@dataclass
class TuneResult:
    """What a finished study produced."""

    out_dir: Path
    storage: str
    counts: dict[str, int]
    best_number: int | None
    best_values: list[float] | None
    best_params: dict[str, Any]
    feasible: bool
    base_metrics: dict[str, dict[str, float]]
    best_metrics: dict[str, dict[str, float]]
    base_values: list[float]
    best_yaml: dict[str, Path]
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def _finished(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    from optuna.trial import TrialState

    return [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]


def _pareto(
    trials: list[optuna.trial.FrozenTrial], directions: list[str]
) -> list[optuna.trial.FrozenTrial]:
    sign = [1.0 if d == "minimize" else -1.0 for d in directions]

    def key(t: optuna.trial.FrozenTrial) -> list[float]:
        return [s * v for s, v in zip(sign, t.values, strict=True)]

    front = []
    for t in trials:
        kt = key(t)
        dominated = any(
            all(a <= b for a, b in zip(key(o), kt, strict=True)) and key(o) != kt for o in trials
        )
        if not dominated:
            front.append(t)
    return front


def _select_best(
    trials: list[optuna.trial.FrozenTrial], directions: list[str]
) -> tuple[optuna.trial.FrozenTrial | None, bool, list[optuna.trial.FrozenTrial]]:
    """Best feasible trial (or the least infeasible), and the Pareto front when several values."""
    if not trials:
        return None, False, []
    feasible = [t for t in trials if t.user_attrs.get("feasible", True)]
    pool = (
        feasible
        or sorted(
            trials, key=lambda t: sum(max(c, 0.0) for c in t.user_attrs.get("constraints", [0.0]))
        )[:1]
    )
    if len(directions) == 1:
        sign = 1.0 if directions[0] == "minimize" else -1.0
        return min(pool, key=lambda t: (sign * t.values[0], t.number)), bool(feasible), pool
    front = _pareto(pool, directions)
    # The representative point: smallest sum of the objectives normalised over the front.
    lows = [min(t.values[i] for t in front) for i in range(len(directions))]
    highs = [max(t.values[i] for t in front) for i in range(len(directions))]

    def knee(t: optuna.trial.FrozenTrial) -> float:
        total = 0.0
        for i, d in enumerate(directions):
            span = highs[i] - lows[i] or 1.0
            x = (t.values[i] - lows[i]) / span
            total += x if d == "minimize" else 1.0 - x
        return total

    return min(front, key=lambda t: (knee(t), t.number)), bool(feasible), front


def _atomic_write(path: Path, text: str) -> None:
    tmp = rundir.temporary_path(path)  # recognisably named: cleaned if left (issue 15)
    tmp.write_text(text)
    os.replace(tmp, path)


def _trials_csv(study: optuna.Study, problem: TuneProblem) -> str:
    names = study.user_attrs.get("objective_names", problem.spec.objective.names)
    keys = list(problem.spec.search)
    metric_cols = [(n, m) for n in problem.names for m in METRIC_NAMES]
    header = ["number", "state"] + [f"value_{n}" for n in names]
    header += ["feasible"] + [f"constraint_{c}" for c in problem.spec.constraints]
    header += [f"param_{k}" for k in keys] + [f"{n}.{m}" for n, m in metric_cols]
    header += ["base", "note", "datetime_start", "datetime_complete", "duration_s"]
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(header)
    for t in study.get_trials(deepcopy=False):
        attrs = t.user_attrs
        values = list(t.values) if t.values is not None else [None] * len(names)
        constraints = attrs.get("constraints", []) if problem.spec.constraints else []
        constraints = list(constraints) + [None] * (
            len(problem.spec.constraints) - len(constraints)
        )
        results = attrs.get("metrics", {})
        note = attrs.get("error") or ""
        if t.state.name == "FAIL":
            note = note or attrs.get("interrupted") or ("surplus" if attrs.get("surplus") else "")
        elif "failed_trial" in t.system_attrs:
            note = note or f"retry of trial {t.system_attrs['failed_trial']}"
        duration = t.duration.total_seconds() if t.duration is not None else None
        row = [t.number, t.state.name, *values, attrs.get("feasible", ""), *constraints]
        row += [t.params.get(k, "") for k in keys]
        row += [results.get(n, {}).get(m, "") for n, m in metric_cols]
        row += [
            bool(attrs.get("base", False)),
            note,
            t.datetime_start or "",
            t.datetime_complete or "",
            duration,
        ]
        writer.writerow(["" if v is None else v for v in row])
    return buffer.getvalue()


def markdown_table(base: dict[str, float], best: dict[str, float], keys: Sequence[str]) -> str:
    """``| metric | default | tuned |`` rows for ``keys``."""
    lines = ["| metric | default | tuned |", "|---|---:|---:|"]
    for key in keys:
        a, b = base.get(key), best.get(key)
        lines.append(f"| {key} | {_fmt(a)} | {_fmt(b)} |")
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float) and value.is_integer() and abs(value) < 1e6:
        return str(int(value))
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def table_keys(problem: TuneProblem) -> list[str]:
    """The metrics worth showing: the objective's and the constraints' first, then the rest."""
    first = problem.spec.objective.metrics + [c.metric for c in problem.spec.constraints]
    rest = [m for m in METRIC_NAMES if m not in first and m != "wall_time_s"]
    return list(dict.fromkeys(first + rest))


def _figures(
    study: optuna.Study, problem: TuneProblem, front: list[Any], out: Path
) -> tuple[list[Path], list[str]]:
    """Optimisation history, parameter importances and the Pareto front, as PNG; never raises."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import optuna
    from optuna.trial import TrialState
    from optuna.visualization import matplotlib as ovm

    files: list[Path] = []
    notes: list[str] = []
    names = problem.spec.objective.names
    targets: list[tuple[str, Callable[[Any], float] | None]]
    if len(names) == 1:
        targets = [(names[0], None)]
    else:
        targets = [(n, _value_getter(i)) for i, n in enumerate(names)]
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))

    def save(ax: Any, name: str) -> None:
        figure = ax.figure if hasattr(ax, "figure") else ax.flat[0].figure
        figure.set_size_inches(8, 5)
        figure.tight_layout()
        path = out / name
        figure.savefig(path, dpi=110)
        plt.close(figure)
        files.append(path)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name, target in targets:
            suffix = "" if len(targets) == 1 else f"_{name}"
            try:
                save(
                    ovm.plot_optimization_history(study, target=target, target_name=name),
                    f"history{suffix}.png",
                )
            except Exception as error:  # a figure must never lose a finished study
                notes.append(f"history{suffix}.png not drawn: {error}")
            varied = [
                k for k in problem.spec.search if len({repr(t.params.get(k)) for t in complete}) > 1
            ]
            if len(complete) < 2 or not varied:
                notes.append(
                    f"importances{suffix}.png not drawn: needs >= 2 complete trials "
                    "that vary a parameter"
                )
                continue
            try:
                evaluator = _importance_evaluator(problem.spec.seed)
                ax = ovm.plot_param_importances(
                    study, evaluator=evaluator, target=target, target_name=name
                )
                save(ax, f"importances{suffix}.png")
            except Exception as error:
                notes.append(f"importances{suffix}.png not drawn: {error}")
        if len(names) in (2, 3) and complete:
            try:
                ax = ovm.plot_pareto_front(
                    study,
                    target_names=names,
                    constraints_func=_constraints_of
                    if problem.spec.constraints and not _set_constraint()
                    else None,
                )
                save(ax, "pareto.png")
            except Exception as error:
                notes.append(f"pareto.png not drawn: {error}")
    del optuna
    return files, notes


def _value_getter(index: int) -> Callable[[Any], float]:
    return lambda trial: float(trial.values[index])


def _importance_evaluator(seed: int) -> Any:
    """The fANOVA evaluator with scikit-learn installed, else PED-ANOVA (needs no sklearn)."""
    from optuna import importance

    try:
        import sklearn  # noqa: F401

        return importance.FanovaImportanceEvaluator(seed=seed)
    except ImportError:
        return importance.PedAnovaImportanceEvaluator()


def finalize(problem: TuneProblem, storage_url: str, out: Path, target: int) -> TuneResult:
    """Write trials.csv, the best experiment YAMLs, summary.json, comparison.md and figures."""
    storage = open_storage(storage_url)
    try:
        study = _load(problem, storage)
        counts = count_trials(study)
        directions: list[str] = list(problem.spec.objective.directions)
        trials = _finished(study)
        best, feasible, front = _select_best(trials, directions)
        notes: list[str] = []
        files: list[Path] = []
        _atomic_write(out / "trials.csv", _trials_csv(study, problem))
        files.append(out / "trials.csv")

        base_trial = next((t for t in trials if t.user_attrs.get("base")), None)
        if base_trial is not None and "metrics" in base_trial.user_attrs:
            base_eval = score(problem, base_trial.user_attrs["metrics"])
        else:
            base_eval = evaluate(problem, {})
        best_params: dict[str, Any] = dict(best.params) if best is not None else {}
        best_metrics = best.user_attrs.get("metrics", {}) if best is not None else {}
        best_yaml: dict[str, Path] = {}
        if best is not None:
            for name, experiment in zip(problem.names, problem.configs(best_params), strict=True):
                path = out / (f"best_{name}.yaml" if len(problem.names) > 1 else "best.yaml")
                header = (
                    f"# Tuned by `dancempc tune` (study {problem.spec.name}, "
                    f"trial {best.number}).\n"
                    f"# Parameters: {json.dumps(best_params)}\n"
                )
                _atomic_write(path, header + cfg.dump(experiment))
                best_yaml[name] = path
                files.append(path)
        if not feasible and best is not None:
            notes.append("no trial satisfies every constraint: best.yaml is the least infeasible")
        summary = {
            "study": problem.spec.name,
            "storage": _redact(storage_url),
            "target_trials": target,
            "counts": counts,
            "objective_names": problem.spec.objective.names,
            "directions": directions,
            "constraints": [str(c) for c in problem.spec.constraints],
            "best": None
            if best is None
            else {
                "number": best.number,
                "values": list(best.values),
                "params": best_params,
                "feasible": feasible,
                "constraints": best.user_attrs.get("constraints"),
            },
            "base": {
                "params": problem.base_params,
                "values": base_eval.values,
                "constraints": base_eval.constraints,
                "metrics": base_eval.metrics,
            },
            "best_metrics": best_metrics,
            "pareto_front": [
                {"number": t.number, "values": list(t.values), "params": t.params} for t in front
            ]
            if len(directions) > 1
            else [],
            "notes": notes,
        }
        if problem.spec.figures:
            figures, figure_notes = _figures(study, problem, front, out)
            files += figures
            notes += figure_notes
        lines = [f"# {problem.spec.name}: tuned vs default", ""]
        for name in problem.names:
            lines += [
                f"## {name}",
                "",
                markdown_table(
                    base_eval.metrics[name], best_metrics.get(name, {}), table_keys(problem)
                ),
                "",
            ]
        _atomic_write(out / "comparison.md", "\n".join(lines))
        files.append(out / "comparison.md")
        _atomic_write(out / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
        files.append(out / "summary.json")
        return TuneResult(
            out_dir=out,
            storage=_redact(storage_url),
            counts=counts,
            best_number=None if best is None else best.number,
            best_values=None if best is None else list(best.values),
            best_params=best_params,
            feasible=feasible,
            base_metrics=base_eval.metrics,
            best_metrics=best_metrics,
            base_values=base_eval.values,
            best_yaml=best_yaml,
            files=files,
            notes=notes,
        )
    finally:
        storage.engine.dispose()


# ---------------------------------------------------------------------------------- the job


def run_tune(
    spec_path: str | Path,
    out: str | Path | None = None,
    workers: int = 1,
    storage: str | None = None,
    trials: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> TuneResult:
    """Run (or resume) the study of a tuning spec and write its results.

    Parameters
    ----------
    spec_path
        The tuning spec YAML.
    out
        Output directory (default ``runs/tune-<name>``); holds the SQLite study by default.
    workers
        Local worker processes on the same storage.
    storage
        An SQLAlchemy URL; default ``sqlite:///<out>/study.db``.
    trials
        The study's total trial count; overrides the spec's ``n_trials``.
    progress
        Called as ``progress(counted_trials, target)``.

    Raises
    ------
    TuneSpecError
        If the spec is invalid (before any trial runs).
    TuneStorageError
        If the storage cannot be opened or holds a study of another spec.
    KeyboardInterrupt
        On Ctrl-C or SIGTERM; the study is kept and the same call resumes it.
    """
    import optuna

    spec = load_spec(spec_path)
    problem = prepare(spec, str(spec_path))
    if workers < 1:
        raise TuneSpecError([("--workers", workers, "an integer >= 1")], str(spec_path))
    target = trials if trials is not None else spec.n_trials
    if target < 1:
        raise TuneSpecError([("--trials", target, "an integer >= 1")], str(spec_path))
    if spec.sampler.kind == "grid":
        size = math.prod(len(p.grid_values() or []) for p in spec.search.values())
        if target > size:
            log.warning("the grid has %d points: the study stops at %d trials", size, size)
            target = size
    out_dir = Path(out) if out is not None else Path("runs") / f"tune-{spec.name}"
    out_dir.mkdir(parents=True, exist_ok=True)
    storage_url = storage or default_storage(out_dir)

    optuna.logging.set_verbosity(
        optuna.logging.INFO if log.isEnabledFor(logging.DEBUG) else optuna.logging.ERROR
    )
    rdb = open_storage(storage_url)
    try:
        study = open_study(problem, rdb)
        fail_dead_trials(study)
        if spec.include_base and not study.get_trials(deepcopy=False):
            _enqueue_base(study, problem)
    finally:
        rdb.engine.dispose()
    if workers == 1:
        work(problem, storage_url, target, 0, progress)
    else:
        _run_workers(problem, storage_url, target, workers, progress)
    return finalize(problem, storage_url, out_dir, target)


def _enqueue_base(study: optuna.Study, problem: TuneProblem) -> None:
    distributions = problem.distributions
    for key, value in problem.base_params.items():
        dist = distributions[key]
        try:
            contained = dist._contains(dist.to_internal_repr(value))
        except Exception:
            contained = False
        if not contained:
            log.info("base value %s = %r is outside the search space: not enqueued", key, value)
            return
    study.enqueue_trial(problem.base_params, user_attrs={"base": True}, skip_if_exists=True)


# ------------------------------------------------------------------------------------- CLI
