"""``run_tune``: one tuning job, from the spec to the written results."""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from pathlib import Path

from dancempc.tune.problem import prepare
from dancempc.tune.report import TuneResult, finalize
from dancempc.tune.spec import TuneSpecError, load_spec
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

__all__ = ["run_tune"]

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
