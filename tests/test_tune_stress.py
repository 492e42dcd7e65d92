"""Many workers and processes on one fresh study: no crash, no duplicate, exactly --trials trials.

What is under test is the study machinery (creation, the enqueued base trial, admission, sampler
seeds), so the trials score a deterministic function of their parameters instead of simulating:
a trial takes milliseconds, which makes the processes contend for the storage far more often than
real trials would. The journal store (the default) and PostgreSQL (DANCEMPC_TEST_POSTGRES_URL, or a
throwaway server; see ``postgres_url`` in conftest.py) each get 20 runs of ``--workers 2`` and 20
of two concurrent processes, every run on a fresh store. Worker failures use deterministic faults.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import traceback
import uuid
from pathlib import Path

import pytest
import yaml

from dancempc import tune
from dancempc.cli import main
from dancempc.tune import problem as tune_problem

DATA = Path(__file__).resolve().parent / "data"
RUNS = 20
TRIALS = 6


def _fake_evaluate(problem: tune.TuneProblem, params: dict) -> tune.Evaluation:
    """Metrics as a smooth function of the parameters (the base's own values when absent)."""
    values = {**problem.base_params, **params}
    k1 = float(values["corrector.paper.k1"])
    damping = float(values["intent.admittance.damping_ns_per_m"])
    metrics = dict.fromkeys(tune.METRIC_NAMES, 0.0)
    metrics.update(track_rms_m=(k1 - 0.3) ** 2, force_rms_n=damping / 100.0)
    return tune.score(problem, {name: dict(metrics) for name in problem.names})


@pytest.fixture
def fast_trials(monkeypatch):
    """Forked workers inherit the patched module."""
    monkeypatch.setattr(tune_problem, "evaluate", _fake_evaluate)
    monkeypatch.setattr("dancempc.tune.report.evaluate", _fake_evaluate)


def _spec(tmp_path: Path, **changes: object) -> Path:
    data = yaml.safe_load((DATA / "tune_small.yaml").read_text())
    data["experiments"] = [{"path": str((DATA / "../../experiments/ccl_push.yaml").resolve())}]
    data.update(include_base=True, name=f"stress_{uuid.uuid4().hex[:10]}", **changes)
    path = tmp_path / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _run_in_process(spec: Path, out: Path, storage: str, workers: int, log: Path) -> None:
    try:
        result = tune.run_tune(spec, out, workers=workers, storage=storage, trials=TRIALS)
        code = 1 if result.failures else 0
    except BaseException:
        log.write_text(traceback.format_exc())
        code = 1
    os._exit(code)


def _check_study(storage: str, spec: Path) -> None:
    import optuna

    name = yaml.safe_load(spec.read_text())["name"]
    study = optuna.load_study(study_name=name, storage=tune.open_storage(storage))
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state.name == "COMPLETE"]
    assert len(complete) == TRIALS, [(t.number, t.state.name) for t in trials]
    assert {t.state.name for t in trials} <= {"COMPLETE", "FAIL"}  # nothing left behind
    params = [tuple(sorted(t.params.items())) for t in complete]
    assert len(set(params)) == len(params), "duplicate parameter sets"
    assert sum(bool(t.user_attrs.get("base")) for t in trials) == 1  # enqueued exactly once
    for t in trials:
        if t.state.name == "FAIL":
            assert t.user_attrs.get("surplus"), (t.number, t.user_attrs)


def _stress(tmp_path: Path, make_storage, concurrent: bool) -> None:
    context = multiprocessing.get_context("fork")
    for run in range(RUNS):
        storage = make_storage(run)
        spec = _spec(tmp_path)
        logs = [tmp_path / f"{spec.stem}-{i}.log" for i in range(2)]
        if concurrent:  # two independent `tune` processes on one fresh store
            processes = [
                context.Process(
                    target=_run_in_process,
                    args=(spec, tmp_path / f"{spec.stem}-out{i}", storage, 1, logs[i]),
                )
                for i in range(2)
            ]
        else:
            processes = [
                context.Process(
                    target=_run_in_process,
                    args=(spec, tmp_path / f"{spec.stem}-out0", storage, 2, logs[0]),
                )
            ]
        for process in processes:
            process.start()
        for process in processes:
            process.join(timeout=300)
        crashed = [p.exitcode for p in processes if p.exitcode != 0]
        details = "\n".join(p.read_text() for p in logs if p.exists())
        assert not crashed, f"run {run}: exit codes {crashed}\n{details}"
        _check_study(storage, spec)
        summary = json.loads((tmp_path / f"{spec.stem}-out0" / "summary.json").read_text())
        assert summary["counts"]["COMPLETE"] == TRIALS and summary["failures"] == []


@pytest.mark.slow
@pytest.mark.parametrize("concurrent", [False, True], ids=["workers-2", "two-processes"])
def test_stress_on_a_fresh_journal_store(tmp_path, fast_trials, concurrent):
    _stress(tmp_path, lambda run: str(tmp_path / f"study-{run}.journal"), concurrent)


@pytest.mark.slow
@pytest.mark.postgres
@pytest.mark.parametrize("concurrent", [False, True], ids=["workers-2", "two-processes"])
def test_stress_on_a_fresh_postgresql_database(tmp_path, fast_trials, postgres_url, concurrent):
    """Each run on a new database, so the processes also race to create Optuna's tables."""
    import sqlalchemy

    admin = sqlalchemy.create_engine(
        tune.parse_storage(postgres_url).engine_url(), isolation_level="AUTOCOMMIT"
    )
    created: list[str] = []

    def fresh(run: int) -> str:
        name = f"dancempc_stress_{uuid.uuid4().hex[:10]}"
        with admin.connect() as connection:
            connection.exec_driver_sql(f"CREATE DATABASE {name}")
        created.append(name)
        return str(
            sqlalchemy.engine.make_url(postgres_url)
            .set(database=name)
            .render_as_string(hide_password=False)
        )

    try:
        _stress(tmp_path, fresh, concurrent)
    finally:
        with admin.connect() as connection:
            for name in created:
                connection.exec_driver_sql(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
        admin.dispose()


def _fault_once(flag: Path, action):
    """An evaluate that runs ``action`` in the first process to claim ``flag``, else is fast."""

    def evaluate(problem, params):
        try:
            os.close(os.open(flag, os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            return _fake_evaluate(problem, params)
        return action()

    return evaluate


@pytest.mark.parametrize("fault", ["SIGKILL", "exception"])
def test_a_failed_worker_is_named_and_the_others_finish_the_study(
    tmp_path, monkeypatch, capfd, fault
):
    """One of two workers dies (SIGKILL) or its trial raises: exit 3, results written, no trace."""

    def act():
        if fault == "SIGKILL":
            os.kill(os.getpid(), signal.SIGKILL)
        raise RuntimeError("deterministic fault")

    evaluate = _fault_once(tmp_path / "flag", act)
    monkeypatch.setattr(tune_problem, "evaluate", evaluate)
    monkeypatch.setattr("dancempc.tune.report.evaluate", _fake_evaluate)
    spec = _spec(tmp_path, figures=False)
    out = tmp_path / "tune"
    code = main(["tune", str(spec), "--out", str(out), "--workers", "2", "--trials", str(TRIALS)])
    err = capfd.readouterr().err
    assert code == 3
    assert "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["failures"]) == 1
    reason = "killed by SIGKILL" if fault == "SIGKILL" else "RuntimeError: deterministic fault"
    assert reason in summary["failures"][0] and reason in err
    assert summary["counts"]["COMPLETE"] == TRIALS  # the other worker finished the study
    assert (out / "best.yaml").is_file() and (out / "trials.csv").is_file()
    import optuna

    study = optuna.load_study(
        study_name=summary["study"], storage=tune.open_storage(str(out / "study.journal"))
    )
    failed = [t for t in study.trials if t.state.name == "FAIL" and not t.user_attrs.get("surplus")]
    assert len(failed) == 1
    if fault == "SIGKILL":  # its parameters were re-enqueued and run by the other worker
        retried = [
            t for t in study.trials if t.system_attrs.get("failed_trial") == failed[0]._trial_id
        ]
        assert len(retried) == 1 and retried[0].state.name == "COMPLETE"
    else:
        assert "RuntimeError: deterministic fault" in failed[0].user_attrs["error"]


def test_one_worker_whose_trial_raises_still_writes_the_results(tmp_path, monkeypatch, capfd):
    """--workers 1: the failure stops the study early; what it has is reported, exit 3."""
    evaluate = _fault_once(tmp_path / "flag", lambda: (_ for _ in ()).throw(ValueError("bad")))
    monkeypatch.setattr(tune_problem, "evaluate", evaluate)
    monkeypatch.setattr("dancempc.tune.report.evaluate", _fake_evaluate)
    spec = _spec(tmp_path, figures=False)
    out = tmp_path / "tune"
    assert main(["tune", str(spec), "--out", str(out), "--trials", "3"]) == 3
    err = capfd.readouterr().err
    assert "Traceback" not in err and "ValueError: bad" in err
    summary = json.loads((out / "summary.json").read_text())
    assert "ValueError: bad" in summary["failures"][0]
    assert any("0 of 3 trials" in note for note in summary["notes"])
    assert (out / "trials.csv").is_file() and (out / "comparison.md").is_file()


def test_a_journal_trial_no_worker_claimed_is_failed_after_the_grace_period(tmp_path):
    """A process killed between creating a trial and recording itself: retried after 60 s."""
    import datetime

    import optuna

    from dancempc.tune.storage import GRACE_PERIOD_S
    from dancempc.tune.workers import fail_dead_trials

    study = optuna.create_study(storage=tune.open_storage(str(tmp_path / "s.journal")))
    trial = study.ask({"x": optuna.distributions.FloatDistribution(0.0, 1.0)})  # RUNNING
    start = study.trials[0].datetime_start
    soon = start + datetime.timedelta(seconds=GRACE_PERIOD_S - 1)
    assert fail_dead_trials(study, now=soon) == []
    later = start + datetime.timedelta(seconds=GRACE_PERIOD_S + 1)
    assert fail_dead_trials(study, now=later) == [trial.number]
    states = [t.state.name for t in study.trials]
    assert states == ["FAIL", "WAITING"]  # failed, and its parameters re-enqueued
    assert study.trials[1].params == trial.params
