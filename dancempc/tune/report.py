"""The results of a study: trials.csv, best.yaml, summary.json, comparison.md and figures.

:func:`finalize` writes them from whatever the study holds, so they are written even when a worker
failed or no trial completed; a failure is named in ``summary.json`` (``failures``).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dancempc import config as cfg
from dancempc import rundir
from dancempc.tune.problem import Evaluation, TuneProblem, evaluate, score
from dancempc.tune.spec import METRIC_NAMES
from dancempc.tune.storage import StorageLocation, close_storage, count_trials, open_storage
from dancempc.tune.workers import WorkerFailure, constraints_of, optuna_load
from dancempc.tune.workers import _set_constraint as set_constraint

if TYPE_CHECKING:
    import optuna

__all__ = ["TuneResult", "finalize", "markdown_table", "table_keys"]

log = logging.getLogger(__name__)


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
    base_values: list[float] | None
    best_yaml: dict[str, Path]
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)
    """Workers that failed, each named with its reason (empty when none failed)."""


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

    # Optuna's matplotlib plots set a global style (ggplot): keep it inside these figures, so that
    # other figures of the process (dancempc.plots, dancempc.view) look the same after a tune.
    with warnings.catch_warnings(), matplotlib.rc_context():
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
                    constraints_func=constraints_of
                    if problem.spec.constraints and not set_constraint()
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


def _base_evaluation(
    problem: TuneProblem, trials: list[optuna.trial.FrozenTrial], notes: list[str]
) -> Evaluation | None:
    """The default's metrics: from the base trial, else one simulation; None if that fails."""
    base_trial = next((t for t in trials if t.user_attrs.get("base")), None)
    if base_trial is not None and "metrics" in base_trial.user_attrs:
        return score(problem, base_trial.user_attrs["metrics"])
    try:
        return evaluate(problem, {})
    except Exception as error:  # the study's results must be written regardless
        notes.append(f"the default could not be evaluated: {type(error).__name__}: {error}")
        return None


def finalize(
    problem: TuneProblem,
    location: StorageLocation,
    out: Path,
    target: int,
    failures: Sequence[WorkerFailure] = (),
) -> TuneResult:
    """Write trials.csv, the best experiment YAMLs, summary.json, comparison.md and figures."""
    storage = open_storage(location, create=False)
    try:
        study = optuna_load(problem, storage)
        counts = count_trials(study)
        directions: list[str] = list(problem.spec.objective.directions)
        trials = _finished(study)
        best, feasible, front = _select_best(trials, directions)
        notes: list[str] = []
        files: list[Path] = []
        _atomic_write(out / "trials.csv", _trials_csv(study, problem))
        files.append(out / "trials.csv")
        failed = [str(f) for f in failures]
        if counts["counted"] < target:
            notes.append(f"the study has {counts['counted']} of {target} trials")

        base_eval = _base_evaluation(problem, trials, notes)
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
            "storage": str(location),
            "target_trials": target,
            "counts": counts,
            "failures": failed,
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
            "base": None
            if base_eval is None
            else {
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
        base_metrics = base_eval.metrics if base_eval is not None else {}
        lines = [f"# {problem.spec.name}: tuned vs default", ""]
        for name in problem.names:
            lines += [
                f"## {name}",
                "",
                markdown_table(
                    base_metrics.get(name, {}), best_metrics.get(name, {}), table_keys(problem)
                ),
                "",
            ]
        _atomic_write(out / "comparison.md", "\n".join(lines))
        files.append(out / "comparison.md")
        _atomic_write(out / "summary.json", json.dumps(summary, indent=2, default=str) + "\n")
        files.append(out / "summary.json")
        return TuneResult(
            out_dir=out,
            storage=str(location),
            counts=counts,
            best_number=None if best is None else best.number,
            best_values=None if best is None else list(best.values),
            best_params=best_params,
            feasible=feasible,
            base_metrics=base_metrics,
            best_metrics=best_metrics,
            base_values=None if base_eval is None else base_eval.values,
            best_yaml=best_yaml,
            files=files,
            notes=notes,
            failures=failed,
        )
    finally:
        close_storage(storage)
