"""Workers: long-lived ``study.optimize`` loops on the shared study, one process each.

Trial bookkeeping (what makes a kill, a crash and many processes safe):

- A trial *counts* when it is COMPLETE or PRUNED (PRUNED = its configuration is invalid or its
  simulation raised a :class:`~dancempc.errors.DanceMpcError`: a finished, infeasible point).
  FAIL trials never count.
- Each worker runs ``study.optimize`` until Optuna's :class:`~optuna.study.MaxTrialsCallback`
  sees the target reached by trials that are finished, running or waiting; so a worker does not
  start a trial the running ones will make surplus. Two workers may still create a trial at the
  same instant: a new trial that has ``target`` admitted trials (WAITING, RUNNING, COMPLETE,
  PRUNED) numbered before it is surplus, is failed at once (user attribute ``surplus``) and not
  run. States only move WAITING -> RUNNING -> finished and trial numbers are unique, so no more
  than ``target`` trials ever count, however many workers and processes.
- A trial left RUNNING by a process that died is failed and its parameters re-enqueued by
  :class:`~optuna.storages.RetryHeartbeatStaleTrialCallback`: at once when the process ran on this
  machine (the trial records host, boot id, pid and process start time), otherwise by Optuna's
  heartbeat (RDB storages) after :data:`~dancempc.tune.storage.GRACE_PERIOD_S`.
- Every worker samples with its own seed (:func:`worker_seeds`), and TPE runs with
  ``constant_liar``, so workers do not propose the points others are evaluating.
- SIGTERM and Ctrl-C fail the running trial (user attribute ``interrupted``), re-enqueue its
  parameters and stop; re-running the same command resumes.
- A worker whose trial raised an unexpected exception (a bug, not a bad configuration) stops; its
  trial is FAIL with the error; the other workers finish the study and the failure is reported.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import math
import os
import secrets
import signal
import socket
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dancempc.errors import ConfigError, DanceMpcError
from dancempc.tune import problem as tune_problem
from dancempc.tune.spec import ParamSpec
from dancempc.tune.storage import (
    GRACE_PERIOD_S,
    StorageLocation,
    close_storage,
    count_trials,
    open_storage,
    open_study,
    retry_callback,
)

if TYPE_CHECKING:
    import optuna

    from dancempc.tune.problem import TuneProblem

__all__ = [
    "POLL_S",
    "WorkerFailure",
    "fail_dead_trials",
    "make_sampler",
    "run_workers",
    "work",
    "worker_seeds",
]

log = logging.getLogger(__name__)

POLL_S = 0.5
"""How often an idle worker or the parent of local workers looks at the storage [s]."""


@dataclass(frozen=True)
class WorkerFailure:
    """A worker that stopped before the study was complete, and why."""

    worker: int
    pid: int | None
    reason: str

    def __str__(self) -> str:
        return f"worker {self.worker} (pid {self.pid}): {self.reason}"


class WorkerError(DanceMpcError, RuntimeError):
    """A trial raised an unexpected exception; the worker stops."""


# ------------------------------------------------------------------------------- sampling


def worker_seeds(seed: int, workers: int, created: bool) -> list[int]:
    """One sampler seed per worker.

    The process that created the study draws them from the spec's ``seed`` alone, so a fresh
    study is reproducible; any other process (a resume, a second machine) mixes in fresh entropy,
    so two processes never share a seed.
    """
    import numpy as np

    entropy = [seed] if created else [seed, secrets.randbits(63)]
    children = np.random.SeedSequence(entropy).spawn(workers)
    return [int(c.generate_state(1)[0]) for c in children]


def make_sampler(problem: TuneProblem, seed: int) -> optuna.samplers.BaseSampler:
    """The spec's sampler with this worker's seed."""
    import optuna

    spec = problem.spec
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
            constant_liar=True,
            constraints_func=constraints_of if spec.constraints and not _set_constraint() else None,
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


def constraints_of(trial: optuna.trial.FrozenTrial) -> Sequence[float]:
    """A finished trial's constraint values (Optuna < 5's ``constraints_func``)."""
    return list(trial.user_attrs.get("constraints", [1.0]))


def _suggest(trial: optuna.Trial, key: str, param: ParamSpec) -> Any:
    if param.type == "categorical":
        return trial.suggest_categorical(key, param.choices)  # type: ignore[arg-type]
    assert param.low is not None and param.high is not None
    if param.type == "int":
        step = int(param.step) if param.step is not None else 1
        return trial.suggest_int(key, int(param.low), int(param.high), step=step, log=param.is_log)
    return trial.suggest_float(key, param.low, param.high, step=param.step, log=param.is_log)


# ------------------------------------------------------------------------- process identity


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


def _identity(index: int) -> dict[str, Any]:
    pid = os.getpid()
    return {
        "host": socket.gethostname(),
        "boot": _boot_id(),
        "pid": pid,
        "start": _proc_start_ticks(pid),
        "index": index,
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


def _unclaimed_for(trial: optuna.trial.FrozenTrial, now: datetime.datetime) -> float:
    """Seconds a RUNNING trial has been without a worker identity (0 if it has one)."""
    if "worker" in trial.user_attrs or trial.datetime_start is None:
        return 0.0
    return (now - trial.datetime_start).total_seconds()


def fail_dead_trials(study: optuna.Study, now: datetime.datetime | None = None) -> list[int]:
    """Fail the RUNNING trials whose process on this machine is gone; re-enqueue their parameters.

    Trials of other machines are left to Optuna's heartbeat (RDB storages). A journal has no
    heartbeat, so there a RUNNING trial that never recorded its worker (the process died in the
    milliseconds after creating it) is failed after :data:`GRACE_PERIOD_S`. Returns the failed
    trial numbers.
    """
    from optuna.exceptions import UpdateFinishedTrialError
    from optuna.storages._heartbeat import is_heartbeat_enabled
    from optuna.trial import TrialState

    storage = study._storage
    now = now or datetime.datetime.now()
    heartbeat = is_heartbeat_enabled(storage)
    failed = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        worker = trial.user_attrs.get("worker")
        if isinstance(worker, dict) and _is_dead_local(worker):
            reason = f"worker process {worker['pid']} died"
        elif not heartbeat and _unclaimed_for(trial, now) > GRACE_PERIOD_S:
            reason = f"no worker claimed it for {GRACE_PERIOD_S} s"
        else:
            continue
        try:
            storage.set_trial_user_attr(trial._trial_id, "interrupted", reason)
            if storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL):
                failed.append(trial.number)
                retry_callback()(study, storage.get_trial(trial._trial_id))
        except UpdateFinishedTrialError:
            continue  # another process got there first
    if failed:
        log.warning("trials %s FAIL: their worker process died; parameters re-enqueued", failed)
    return failed


# ------------------------------------------------------------------------------- the worker


class _SurplusTrialError(Exception):
    """The trial would exceed the study's total; it is failed and not run."""


class _Interrupted(KeyboardInterrupt):
    """SIGTERM, turned into an exception so the running trial is failed cleanly."""


def raise_interrupted(signum: int, frame: Any) -> None:
    """Raise once; later SIGTERM/SIGINT are ignored so the clean-up (fail, re-enqueue) finishes."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    raise _Interrupted(f"signal {signum}")


ADMITTED = ("WAITING", "RUNNING", "COMPLETE", "PRUNED")
"""States of the trials that count, or will once finished, towards the study's total."""


class _Objective:
    """The Optuna objective of one worker; remembers which trial it runs."""

    def __init__(self, problem: TuneProblem, target: int, index: int) -> None:
        self.problem = problem
        self.target = target
        self.index = index
        self.number: int | None = None
        self.surplus = False

    def __call__(self, trial: optuna.Trial) -> Any:
        import optuna
        from optuna.trial import TrialState

        self.number, self.surplus = trial.number, False
        trial.set_user_attr("worker", _identity(self.index))
        admitted = tuple(TrialState[s] for s in ADMITTED)
        ahead = [t for t in trial.study.get_trials(deepcopy=False, states=admitted)]
        if sum(1 for t in ahead if t.number < trial.number) >= self.target:
            self.surplus = True
            trial.set_user_attr("surplus", True)
            raise _SurplusTrialError(f"trial {trial.number}: the study already has {self.target}")
        problem = self.problem
        n_constraints = len(problem.spec.constraints)
        params = {key: _suggest(trial, key, p) for key, p in problem.spec.search.items()}
        try:
            evaluation = tune_problem.evaluate(problem, params)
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
        except Exception as error:
            message = f"{type(error).__name__}: {error}"
            trial.set_user_attr("error", message)
            raise WorkerError(f"trial {trial.number} raised {message}") from error
        trial.set_user_attr("metrics", evaluation.metrics)
        _record_constraints(trial, problem, evaluation.constraints)
        trial.set_user_attr("feasible", evaluation.feasible)
        if not all(math.isfinite(v) for v in evaluation.values):
            trial.set_user_attr("error", "non-finite objective")
            raise optuna.TrialPruned("non-finite objective value")
        return evaluation.values[0] if len(evaluation.values) == 1 else evaluation.values


def work(
    problem: TuneProblem,
    location: StorageLocation,
    target: int,
    seed: int,
    index: int = 0,
    progress: Callable[[int, int], None] | None = None,
    clock: Any = time,
) -> None:
    """Run trials on the study until it has ``target`` counted trials.

    Raises
    ------
    KeyboardInterrupt
        On Ctrl-C or SIGTERM, after the running trial was failed and re-enqueued.
    WorkerError
        If a trial raised an unexpected exception (the trial is FAIL with the error).
    """
    import optuna
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    storage = open_storage(location, create=False)
    try:
        study, _ = open_study(problem, storage, make_sampler(problem, seed))
        objective = _Objective(problem, target, index)
        enough = MaxTrialsCallback(target, states=tuple(TrialState[s] for s in ADMITTED))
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
                clock.sleep(POLL_S)  # the last trials run elsewhere: wait for them (or their death)
                continue
            callbacks: list[Any] = [enough]
            if progress is not None:
                callbacks.append(lambda s, t: progress(count_trials(s)["counted"], target))
            try:
                study.optimize(
                    objective,
                    callbacks=callbacks,
                    catch=(_SurplusTrialError,),
                    gc_after_trial=False,
                )
            except KeyboardInterrupt:
                _retry_interrupted(study, objective.number)
                raise
            if objective.surplus:
                clock.sleep(POLL_S)
    finally:
        close_storage(storage)


def _retry_interrupted(study: optuna.Study, number: int | None) -> None:
    """Re-enqueue the parameters of this worker's interrupted trial (now FAIL)."""
    from optuna.trial import TrialState

    if number is None:
        return
    for trial in study.get_trials(deepcopy=False, states=(TrialState.FAIL,)):
        if trial.number == number and not trial.user_attrs.get("surplus"):
            retry_callback()(study, trial)
            log.warning("trial %d interrupted: FAIL, parameters re-enqueued", number)


# --------------------------------------------------------------------------- worker processes


def _set_parent_death_signal() -> None:
    """Linux: the worker gets SIGKILL when its parent dies, so a killed tune leaves no orphans."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def _child_main(
    problem: TuneProblem,
    location: StorageLocation,
    target: int,
    seed: int,
    index: int,
    failures: Any,
) -> None:
    _set_parent_death_signal()
    signal.signal(signal.SIGTERM, raise_interrupted)
    signal.signal(signal.SIGINT, raise_interrupted)
    try:
        work(problem, location, target, seed, index)
    except KeyboardInterrupt:
        sys.exit(130)
    except DanceMpcError as error:
        failures.put((index, os.getpid(), location.redact(str(error))))
        sys.exit(1)
    except Exception as error:  # never a traceback from a worker: the parent reports it
        failures.put((index, os.getpid(), location.redact(f"{type(error).__name__}: {error}")))
        sys.exit(1)


def _describe_exit(code: int | None) -> str:
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def run_workers(
    problem: TuneProblem,
    location: StorageLocation,
    target: int,
    seeds: Sequence[int],
    progress: Callable[[int, int], None] | None = None,
    clock: Any = time,
) -> list[WorkerFailure]:
    """Run one forked worker process per seed until the study is complete or they all stopped.

    A worker that dies has its running trial failed and re-enqueued at once, for the others to
    run. Returns the workers that failed (empty if none).

    Raises
    ------
    KeyboardInterrupt
        On Ctrl-C or SIGTERM, after every worker was stopped (each fails and re-enqueues its
        running trial).
    """
    import multiprocessing

    context = multiprocessing.get_context("fork")
    queue = context.SimpleQueue()
    processes = [
        context.Process(
            target=_child_main, args=(problem, location, target, seed, i, queue), daemon=False
        )
        for i, seed in enumerate(seeds)
    ]
    for process in processes:
        process.start()
    storage = None
    try:
        storage = open_storage(location, create=False)
        study = optuna_load(problem, storage)
        while True:
            alive = [p.is_alive() for p in processes]  # also reaps the dead ones
            fail_dead_trials(study)
            if progress is not None:
                progress(count_trials(study)["counted"], target)
            if not any(alive):
                break
            clock.sleep(POLL_S)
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
            close_storage(storage)
    reasons: dict[int, str] = {}
    while not queue.empty():
        index, _, reason = queue.get()
        reasons[index] = reason
    failures = []
    for i, process in enumerate(processes):
        if process.exitcode != 0:
            reason = reasons.get(i) or _describe_exit(process.exitcode)
            failures.append(WorkerFailure(i, process.pid, reason))
    for failure in failures:
        log.error("tuning %s", failure)
    return failures


def optuna_load(problem: TuneProblem, storage: optuna.storages.BaseStorage) -> optuna.Study:
    """Load the (existing) study of ``problem``."""
    import optuna

    return optuna.load_study(study_name=problem.spec.name, storage=storage)
