"""A tuning problem: the spec's experiments loaded and checked, and the scoring of one trial."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dancempc import config as cfg
from dancempc.errors import ConfigError, DanceMpcError
from dancempc.metrics import spec as metric_spec
from dancempc.tune.spec import TuneSpec, TuneSpecError

if TYPE_CHECKING:
    import optuna

    from dancempc.config import ExperimentConfig

__all__ = ["Evaluation", "TuneProblem", "evaluate", "prepare", "score"]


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
        an experiment, a search range's end or a choice is not a valid value of its key, or the
        objective or a constraint reads a metric an experiment never defines (partner_lag_s
        without a leading partner).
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
    problems: list[tuple[str, Any, str]] = _undefined_metrics(spec, experiments)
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


def _undefined_metrics(
    spec: TuneSpec, experiments: list[ExperimentConfig]
) -> list[tuple[str, Any, str]]:
    """The objective's and constraints' metrics that some experiment never defines.

    A leading-partner metric (:attr:`dancempc.metrics.MetricSpec.leading_only`) is null in a run
    without a leading partner: a study could not score its first trial.
    """
    lonely = [e.name for e in experiments if e.human.kind != "leading"]
    if not lonely:
        return []
    part = "minimize" if spec.objective.minimize is not None else "pareto"
    used = [(f"objective.{part}.{m}", m) for m in spec.objective.metrics]
    used += [(f"constraints.{i}", c.metric) for i, c in enumerate(spec.constraints)]
    return [
        (
            key,
            metric,
            f"a metric of every experiment; {metric} needs a leading partner (human.kind: "
            f"leading), which {', '.join(lonely)} has not",
        )
        for key, metric in used
        if metric_spec(metric).leading_only
    ]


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
    raise ConfigError([(key, None, cfg.unknown_key_reason(key))])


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


def _used_metrics(spec: TuneSpec) -> list[str]:
    """The metrics the objective and the constraints read."""
    return list(dict.fromkeys([*spec.objective.metrics, *(c.metric for c in spec.constraints)]))


def score(problem: TuneProblem, results: dict[str, dict[str, float]]) -> Evaluation:
    """Objective and constraint values from per-experiment metrics.

    Raises
    ------
    DanceMpcError
        If a metric the spec reads is missing from an experiment's results (null in its run):
        the worker prunes the trial.
    """
    spec = problem.spec

    for name in problem.names:
        missing = [m for m in _used_metrics(spec) if m not in results[name]]
        if missing:
            raise DanceMpcError(
                f"metric(s) {', '.join(missing)} undefined (null) on experiment {name}: "
                "partner_lag_s is null where the robot or the partner never moved"
            )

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
