"""`dancempc tune`: search quality, resuming after a kill, parallel workers, PostgreSQL, bad specs.

Every tune here runs the 1.0 s paper-mode scenario of ``tests/data/tune_small.yaml``.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml

from dancempc import metrics, tune
from dancempc.cli import main

DATA = Path(__file__).resolve().parent / "data"
SPEC = DATA / "tune_small.yaml"
REPO = Path(__file__).resolve().parents[1]
DETERMINISTIC = [m.name for m in metrics.METRICS if not m.timing]


def _spec(tmp_path: Path, **changes: object) -> Path:
    """A copy of the small spec (experiment path made absolute) with top-level changes."""
    data = yaml.safe_load(SPEC.read_text())
    data["experiments"] = [{"path": str((DATA / "../../experiments/ccl_push.yaml").resolve())}]
    data.update(changes)
    path = tmp_path / f"spec-{uuid.uuid4().hex[:6]}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _trials(storage: str, name: str = "tune_small") -> list:
    import optuna

    try:
        study = optuna.load_study(study_name=name, storage=tune.open_storage(storage))
    except KeyError:  # not created yet
        return []
    return study.get_trials(deepcopy=False)


def _states(storage: str, name: str = "tune_small") -> dict[int, str]:
    return {t.number: t.state.name for t in _trials(storage, name)}


def _running_with_worker(storage: str) -> bool:
    return any(t.state.name == "RUNNING" and "worker" in t.user_attrs for t in _trials(storage))


def _complete(storage: str, name: str = "tune_small") -> dict[int, tuple]:
    import optuna

    study = optuna.load_study(study_name=name, storage=tune.open_storage(storage))
    return {
        t.number: (tuple(t.values), tuple(sorted(t.params.items())))
        for t in study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    }


def test_small_tune_beats_the_base_and_its_best_yaml_reruns_to_the_same_metrics(tmp_path):
    """8 TPE trials improve on the base; best.yaml runs with `dancempc run` to the same metrics."""
    spec_path = _spec(tmp_path, n_trials=8, figures=True)
    out = tmp_path / "tune"
    assert main(["tune", str(spec_path), "--out", str(out)]) == 0

    problem = tune.prepare(tune.load_spec(spec_path))
    base = tune.evaluate(problem, {})  # the base experiment, run independently
    summary = json.loads((out / "summary.json").read_text())
    best_value = summary["best"]["values"][0]
    assert summary["counts"]["COMPLETE"] == 8
    assert best_value <= base.values[0]
    assert best_value < 0.97 * base.values[0]  # k1 = 0.6 is not the best for tracking here
    assert summary["base"]["values"][0] == pytest.approx(base.values[0], rel=1e-12)

    for name in ("trials.csv", "best.yaml", "comparison.md", "history.png", "importances.png"):
        assert (out / name).is_file(), name
    assert len((out / "trials.csv").read_text().strip().splitlines()) == 1 + 8

    run_dir = tmp_path / "rerun"
    assert main(["run", str(out / "best.yaml"), "--out", str(run_dir)]) == 0
    rerun = json.loads((run_dir / "metrics.json").read_text())
    recorded = summary["best_metrics"]["ccl_push"]
    for key in DETERMINISTIC:
        if rerun[key] is None:  # not defined for this scenario (partner_lag_s): not recorded
            assert key not in recorded, key
            continue
        assert rerun[key] == pytest.approx(recorded[key], rel=1e-9, abs=1e-12), key
    assert tune.score(problem, {"ccl_push": rerun}).values[0] == pytest.approx(best_value, rel=1e-9)


_BLOCK_THIRD_TRIAL = """
import pathlib, sys, time
from dancempc.tune import problem
marker, real, calls = pathlib.Path(sys.argv[1]), problem.evaluate, []
def evaluate(tune_problem, params):
    calls.append(params)
    if len(calls) == 3:  # two trials are finished: say so, then stay mid-trial until killed
        marker.touch()
        while True:
            time.sleep(0.05)
    return real(tune_problem, params)
problem.evaluate = evaluate
from dancempc.cli import main
sys.exit(main(sys.argv[2:]))
"""
"""``python -c`` program: `dancempc tune` whose third trial blocks (a deterministic mid-trial)."""


@pytest.mark.parametrize("signum", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_a_killed_tune_resumes_and_keeps_every_finished_trial(tmp_path, signum):
    """Kill `dancempc tune` mid-trial; the same command completes the study, losing nothing.

    Mid-trial is made deterministic, not timed: the killed process's third trial blocks after it
    touched a marker file (a trial is ~50 ms on a quiet machine, faster than any polling).
    """
    spec_path = _spec(tmp_path)
    out = tmp_path / "tune"
    db = str(out / "study.journal")
    marker = tmp_path / "third-trial-started"
    command = [sys.executable, "-c", _BLOCK_THIRD_TRIAL, str(marker)]
    command += ["tune", str(spec_path), "--out", str(out), "--trials", "4"]
    process = subprocess.Popen(
        command, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 300.0  # a hang guard only
    while not marker.exists() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert process.poll() is None, process.stderr.read().decode() if process.stderr else ""
    assert marker.exists(), "the third trial never started"
    states = _states(db)
    assert sum(s == "COMPLETE" for s in states.values()) == 2 and _running_with_worker(db)
    process.send_signal(signum)
    code = process.wait(timeout=60)
    assert code == (-9 if signum == signal.SIGKILL else 143)

    storage = db
    before = _complete(storage)
    assert len(before) >= 2
    assert "RUNNING" in _states(db).values() or signum == signal.SIGTERM

    assert main(["tune", str(spec_path), "--out", str(out), "--trials", "4"]) == 0
    after = _complete(storage)
    assert len(after) == 4
    for number, record in before.items():  # every finished trial is kept, unchanged
        assert after[number] == record
    final = _states(db)
    assert "RUNNING" not in final.values() and "WAITING" not in final.values()
    assert sum(s == "FAIL" for s in final.values()) >= 1  # the interrupted one, not counted


def test_two_workers_on_one_journal_storage_finish_exactly_the_requested_trials(tmp_path):
    """--workers 2 runs 5 trials, no more and no fewer; re-running with 7 adds only 2."""
    import optuna

    spec_path = _spec(tmp_path)
    out = tmp_path / "tune"
    assert main(["tune", str(spec_path), "--out", str(out), "--workers", "2", "--trials", "5"]) == 0
    storage = str(out / "study.journal")
    study = optuna.load_study(study_name="tune_small", storage=tune.open_storage(storage))
    complete = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
    assert len(complete) == 5
    assert len({t.user_attrs["worker"]["pid"] for t in complete}) == 2
    assert {t.state.name for t in study.trials} <= {"COMPLETE", "FAIL"}

    assert main(["tune", str(spec_path), "--out", str(out), "--workers", "2", "--trials", "7"]) == 0
    assert len(_complete(storage)) == 7


@pytest.mark.postgres
def test_a_study_on_a_real_postgresql_server(tmp_path, postgres_url):
    """Two workers share one study on PostgreSQL; the storage holds exactly the trials asked for."""
    import optuna

    name = f"tune_pg_{uuid.uuid4().hex[:8]}"
    spec_path = _spec(tmp_path, name=name)
    out = tmp_path / "tune"
    command = ["tune", str(spec_path), "--out", str(out), "--storage", postgres_url]
    assert main([*command, "--workers", "2", "--trials", "2"]) == 0
    assert not (out / "study.journal").exists()
    assert len(_complete(postgres_url, name)) == 2
    assert main([*command, "--trials", "3"]) == 0  # resumes from the server
    assert len(_complete(postgres_url, name)) == 3
    assert (out / "best.yaml").is_file()
    optuna.delete_study(study_name=name, storage=tune.open_storage(postgres_url))


def test_a_search_key_missing_from_the_experiment_fails_before_any_trial(tmp_path, capsys):
    """A search key that is not in the experiment: exit code 2 naming it, and no study."""
    data = yaml.safe_load(SPEC.read_text())
    search = {**data["search"], "corrector.mpc.w_bogus": {"type": "float", "low": 0, "high": 1}}
    spec_path = _spec(tmp_path, search=search)
    out = tmp_path / "tune"
    assert main(["tune", str(spec_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "search.corrector.mpc.w_bogus" in err and "no such key" in err
    assert not (out / "study.journal").exists()

    with pytest.raises(tune.TuneSpecError) as info:
        tune.prepare(tune.load_spec(spec_path))
    assert info.value.keys == ["search.corrector.mpc.w_bogus"]


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        ({"objective": {"minimize": {"track_rms": 1.0}}}, "objective"),
        ({"constraints": ["limit_violation_ticks = 0"]}, "constraints.0"),
        ({"search": {"corrector.paper.k1": {"type": "float", "low": 0.0, "high": 2.0}}}, "k1"),
        ({"samplr": "tpe"}, "samplr"),
    ],
)
def test_bad_specs_are_rejected_with_exit_code_2(tmp_path, capsys, changes, key):
    """Unknown metrics, malformed constraints, out-of-range ends and typos fail, naming the key."""
    assert main(["tune", str(_spec(tmp_path, **changes)), "--out", str(tmp_path / "o")]) == 2
    assert key in capsys.readouterr().err


def test_constraints_and_pareto_objective_are_scored_per_experiment():
    """Constraint values are the worst case over experiments; Pareto values are weighted means."""
    spec = tune.TuneSpec.model_validate(
        {
            "name": "x",
            "experiments": ["a.yaml"],
            "search": {"corrector.paper.k1": {"type": "float", "low": 0, "high": 1}},
            "objective": {"pareto": {"track_rms_m": "minimize", "effort_j": "minimize"}},
            "constraints": ["limit_violation_ticks == 0", "solve_time_p99_s <= 0.005"],
            "n_trials": 3,
        }
    )
    problem = tune.TuneProblem(spec, "x", ["a", "b"], [1.0, 3.0], [], {})
    keys = ("track_rms_m", "effort_j", "limit_violation_ticks", "solve_time_p99_s")
    results = {
        "a": dict(zip(keys, (0.1, 2.0, 0, 0.001), strict=True)),
        "b": dict(zip(keys, (0.3, 1.0, 2, 0.004), strict=True)),
    }
    evaluation = tune.score(problem, results)
    assert evaluation.values == pytest.approx([0.25, 1.25])
    assert evaluation.constraints == pytest.approx([2.0, -0.001])
    assert not evaluation.feasible
    assert spec.objective.directions == ["minimize", "minimize"]
    assert str(spec.constraints[1]) == "solve_time_p99_s <= 0.005"


def test_a_pareto_study_writes_a_non_dominated_front_and_its_figure(tmp_path):
    """Two objectives: the front is non-dominated, feasible, and holds the chosen best trial."""
    spec_path = _spec(
        tmp_path,
        objective={"pareto": {"track_rms_m": "minimize", "effort_j": "minimize"}},
        constraints=["track_rms_m <= 0.04"],
        sampler="random",
        n_trials=4,
        figures=True,
    )
    out = tmp_path / "tune"
    assert main(["tune", str(spec_path), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    front = summary["pareto_front"]
    assert front and (out / "pareto.png").is_file() and (out / "history_effort_j.png").is_file()
    values = [f["values"] for f in front]
    for a in values:
        assert a[0] <= 0.04
        assert not any(b != a and b[0] <= a[0] and b[1] <= a[1] for b in values)
    assert summary["best"]["number"] in {f["number"] for f in front}


def test_grid_values_and_the_grid_sampler_spec():
    """Grid points come from choices, int steps or float steps; a continuous one is refused."""
    assert tune.ParamSpec(type="int", low=10, high=40, step=10).grid_values() == [10, 20, 30, 40]
    assert tune.ParamSpec(type="float", low=0, high=1, step=0.5).grid_values() == [0, 0.5, 1]
    assert tune.ParamSpec(type="categorical", choices=["osqp", "daqp"]).grid_values() == [
        "osqp",
        "daqp",
    ]
    with pytest.raises(ValueError, match="grid"):
        tune.TuneSpec.model_validate(
            {
                "name": "g",
                "experiments": ["a.yaml"],
                "search": {"corrector.paper.k1": {"type": "float", "low": 0, "high": 1}},
                "objective": {"minimize": {"track_rms_m": 1.0}},
                "n_trials": 2,
                "sampler": "grid",
            }
        )


def test_a_sampled_combination_that_breaks_a_cross_field_rule_is_pruned_and_counted(tmp_path):
    """off_force_n = 5 N > on_force_n = 4 N is invalid only jointly: PRUNED, counted, explained."""
    import optuna

    search = {"intent.gate.off_force_n": {"type": "float", "low": 1.0, "high": 5.0, "grid": [2, 5]}}
    spec_path = _spec(tmp_path, search=search, sampler="grid", n_trials=2, figures=False)
    out = tmp_path / "tune"
    assert main(["tune", str(spec_path), "--out", str(out)]) == 0
    study = optuna.load_study(
        study_name="tune_small", storage=tune.open_storage(str(out / "study.journal"))
    )
    states = {t.params["intent.gate.off_force_n"]: t for t in study.trials}
    assert states[2.0].state.name == "COMPLETE"
    assert states[5.0].state.name == "PRUNED"
    assert "off_force_n must be <= on_force_n" in states[5.0].user_attrs["error"]
    assert json.loads((out / "summary.json").read_text())["best"]["params"] == {
        "intent.gate.off_force_n": 2.0
    }


def test_the_shipped_mpc_tuning_spec_is_valid_against_its_experiments():
    """experiments/tune_mpc.yaml loads, and every search key exists in both scenarios."""
    problem = tune.prepare(tune.load_spec(REPO / "experiments" / "tune_mpc.yaml"))
    assert problem.names == ["ccl_push", "leading_partner"]
    assert all(e.corrector.mode == "mpc" for e in problem.experiments)
    assert set(problem.base_params) == set(problem.spec.search)


def test_every_metric_of_the_registry_can_be_an_objective_or_a_constraint(tmp_path):
    """Each name of dancempc.metrics.METRICS validates and is scored from a real evaluation."""
    from dancempc.metrics import METRICS

    problem = tune.prepare(tune.load_spec(_spec(tmp_path)))
    evaluation = tune.evaluate(problem, {})  # one real simulation of the base
    available = set(evaluation.metrics["ccl_push"])
    assert available <= {m.name for m in METRICS}
    assert {m.name for m in METRICS} - available <= {"partner_lag_s"}  # None without a leader
    for metric in (m for m in METRICS if m.name in available):
        spec = tune.TuneSpec.model_validate(
            {
                "name": "every_metric",
                "experiments": ["a.yaml"],
                "search": {"corrector.paper.k1": {"type": "float", "low": 0, "high": 1}},
                "objective": {"minimize": {metric.name: 2.0}},
                "constraints": [f"{metric.name} <= 1e9"],
                "n_trials": 1,
            }
        )
        scored = tune.score(
            tune.TuneProblem(spec, "x", ["ccl_push"], [1.0], [], {}), evaluation.metrics
        )
        value = evaluation.metrics["ccl_push"][metric.name]
        assert scored.values == [pytest.approx(2.0 * value)], metric.name
        assert scored.constraints == [pytest.approx(value - 1e9)], metric.name


def test_a_tune_on_safety_interventions_runs_end_to_end(tmp_path):
    """The metric the old hard-coded list rejected: objective and constraint, two real trials."""
    spec_path = _spec(
        tmp_path,
        objective={"minimize": {"safety_interventions": 1.0, "track_rms_m": 100.0}},
        constraints=["safety_stops <= 0"],
    )
    out = tmp_path / "tune"
    assert main(["tune", str(spec_path), "--out", str(out), "--trials", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["counts"]["COMPLETE"] == 2
    assert summary["constraints"] == ["safety_stops <= 0"]
    assert "safety_interventions" in summary["best_metrics"]["ccl_push"]


@pytest.mark.parametrize(
    ("changes", "key"),
    [
        (
            {"objective": {"minimize": {"force_rms_n": 1.0, "partner_lag_s": 1.0}}},
            "objective.minimize.partner_lag_s",
        ),
        (
            {"objective": {"pareto": {"force_rms_n": "minimize", "partner_lag_s": "minimize"}}},
            "objective.pareto.partner_lag_s",
        ),
        ({"constraints": ["partner_lag_s <= 0.2"]}, "constraints.0"),
    ],
)
def test_a_partner_metric_on_an_experiment_without_a_leading_partner_fails_before_any_trial(
    tmp_path, capsys, changes, key
):
    """partner_lag_s is null without a leading partner: exit 2 naming the metric, the experiment
    and what it needs, and no study (it was a KeyError in the first trial, exit 3)."""
    out = tmp_path / "tune"
    spec_path = _spec(tmp_path, **changes)
    assert main(["tune", str(spec_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert key in err and "partner_lag_s" in err and "ccl_push" in err and "leading" in err
    assert not out.exists()
    with pytest.raises(tune.TuneSpecError) as info:
        tune.prepare(tune.load_spec(spec_path))
    assert info.value.keys == [key]


def test_a_metric_a_run_left_null_fails_the_trial_with_its_name():
    """A leading partner's run whose lag is undefined (the robot never moved: null) is a
    DanceMpcError naming the metric and the experiment (the worker prunes the trial), not a
    KeyError that stops the study."""
    from dancempc.errors import DanceMpcError

    spec = tune.TuneSpec.model_validate(
        {
            "name": "x",
            "experiments": ["a.yaml", "b.yaml"],
            "search": {"corrector.paper.k1": {"type": "float", "low": 0, "high": 1}},
            "objective": {"minimize": {"track_rms_m": 1.0}},
            "constraints": ["partner_lag_s <= 0.3"],
            "n_trials": 3,
        }
    )
    problem = tune.TuneProblem(spec, "x", ["a", "b"], [1.0, 1.0], [], {})
    results = {"a": {"track_rms_m": 0.1, "partner_lag_s": 0.1}, "b": {"track_rms_m": 0.2}}
    with pytest.raises(DanceMpcError, match=r"partner_lag_s.* b\b"):
        tune.score(problem, results)
    results["b"]["partner_lag_s"] = 0.5
    assert tune.score(problem, results).constraints == pytest.approx([0.2])
