"""``run_tune``: one tuning job, from the spec to the written results."""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dancempc.tune.problem import prepare
from dancempc.tune.report import TuneResult, finalize
from dancempc.tune.spec import TuneSpec, TuneSpecError, load_spec, mode_specs
from dancempc.tune.storage import (
    close_storage,
    default_storage,
    open_storage,
    open_study,
    parse_storage,
)
from dancempc.tune.workers import (
    WorkerError,
    WorkerFailure,
    fail_dead_trials,
    run_workers,
    work,
    worker_seeds,
)

__all__ = ["run_tune", "run_tune_modes"]

log = logging.getLogger(__name__)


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
        Output directory (default ``runs/tune-<name>``); holds the study's journal by default.
    workers
        Local worker processes on the same storage.
    storage
        A journal file path or an SQLAlchemy URL; default ``<out>/study.journal``.
    trials
        The study's total trial count; overrides the spec's ``n_trials``.
    progress
        Called as ``progress(counted_trials, target)``.

    Returns
    -------
    TuneResult
        Always written, also when a worker failed (``failures`` names it).

    Raises
    ------
    TuneSpecError
        If the spec is invalid (before any trial runs).
    TuneStorageError
        If the storage cannot be opened or holds a study of another spec.
    KeyboardInterrupt
        On Ctrl-C or SIGTERM; the study is kept and the same call resumes it.
    """
    spec = load_spec(spec_path)
    if spec.modes is not None:
        raise TuneSpecError(
            [("modes", spec.modes, "absent for run_tune (run_tune_modes runs one study per mode)")],
            str(spec_path),
        )
    out_dir = Path(out) if out is not None else Path("runs") / f"tune-{spec.name}"
    return _run_study(spec, str(spec_path), out_dir, workers, storage, trials, progress)


def run_tune_modes(
    spec_path: str | Path,
    out: str | Path | None = None,
    workers: int = 1,
    storage: str | None = None,
    trials: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str | None, TuneResult]:
    """Run (or resume) every study of a spec: one, or one per entry of its ``modes``.

    Without ``modes`` this is :func:`run_tune` (key ``None``). With them, mode ``m`` runs the
    study ``<name>.m`` (:func:`~dancempc.tune.spec.mode_specs`) into ``<out>/m/`` (its journal
    there too, unless ``storage`` names one storage for all), one mode after the other, and
    ``<out>/modes.json`` and ``<out>/modes.md`` put the modes' default and tuned objective side
    by side. Parameters, errors and interruption as :func:`run_tune`; every mode's spec is
    checked before the first trial of any. ``overrides`` are added to the spec's ``set:``
    (:func:`~dancempc.tune.spec.load_spec`).
    """
    spec = load_spec(spec_path, overrides)
    out_dir = Path(out) if out is not None else Path("runs") / f"tune-{spec.name}"
    studies = mode_specs(spec)
    if spec.modes is None:
        return {None: _run_study(spec, str(spec_path), out_dir, workers, storage, trials, progress)}
    for mode, mode_spec in studies:  # every mode's keys against every experiment, up front
        prepare(mode_spec, f"{spec_path} (mode {mode})")
    results: dict[str | None, TuneResult] = {}
    for i, (mode, mode_spec) in enumerate(studies):
        log.info("tune %s: mode %s", spec.name, mode)

        def overall(done: int, total: int, i: int = i) -> None:  # one bar over every mode
            if progress is not None:
                progress(i * total + done, len(studies) * total)

        results[mode] = _run_study(
            mode_spec, f"{spec_path} (mode {mode})", out_dir / str(mode), workers, storage, trials,
            overall,
        )  # fmt: skip
    _write_modes(spec, results, out_dir)
    return results


def _write_modes(spec: TuneSpec, results: dict[str | None, TuneResult], out_dir: Path) -> None:
    """``modes.json`` and ``modes.md``: each mode's default and tuned objective and parameters."""
    names = spec.objective.names
    rows: dict[str, Any] = {}
    lines = [
        f"# {spec.name}: every mode tuned on the same scenarios",
        "",
        "| mode | trials | " + " | ".join(f"{n} default | {n} tuned" for n in names) + " |",
        "|---|---:|" + "---:|---:|" * len(names),
    ]
    for mode, result in results.items():
        base = result.base_values or [math.nan] * len(names)
        best = result.best_values or [math.nan] * len(names)
        rows[str(mode)] = {
            "study": f"{spec.name}.{mode}",
            "complete": result.counts.get("COMPLETE", 0),
            "base_values": result.base_values,
            "best_values": result.best_values,
            "best_params": result.best_params,
            "feasible": result.feasible,
            "best_yaml": {k: str(v) for k, v in result.best_yaml.items()},
        }
        cells = " | ".join(f"{b:.4g} | {t:.4g}" for b, t in zip(base, best, strict=True))
        lines.append(f"| {mode} | {result.counts.get('COMPLETE', 0)} | {cells} |")
    for path, text in (
        (out_dir / "modes.json", json.dumps({"modes": rows}, indent=1, default=str) + "\n"),
        (out_dir / "modes.md", "\n".join(lines) + "\n"),
    ):
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)


def _run_study(
    spec: TuneSpec,
    source: str,
    out_dir: Path,
    workers: int,
    storage: str | None,
    trials: int | None,
    progress: Callable[[int, int], None] | None,
) -> TuneResult:
    """One study: prepare, open the storage, run the workers, finalize."""
    import optuna

    spec_path = source
    problem = prepare(spec, source)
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
    location = parse_storage(storage or default_storage(out_dir))
    out_dir.mkdir(parents=True, exist_ok=True)

    optuna.logging.set_verbosity(
        optuna.logging.INFO if log.isEnabledFor(logging.DEBUG) else optuna.logging.ERROR
    )
    opened = open_storage(location, workers)
    try:
        study, created = open_study(problem, opened)
        fail_dead_trials(study)
    finally:
        close_storage(opened)  # before forking: no connection is shared with a worker
    seeds = worker_seeds(spec.seed, workers, created)
    import dancempc.simulate  # noqa: F401  (imported once, before the workers fork)

    failures: list[WorkerFailure] = []
    if workers == 1:
        try:
            work(problem, location, target, seeds[0], 0, progress)
        except WorkerError as error:
            log.error("tuning worker 0 failed: %s", error)
            failures.append(WorkerFailure(0, None, str(error)))
    else:
        failures = run_workers(problem, location, target, seeds, progress)
    return finalize(problem, location, out_dir, target, failures)
