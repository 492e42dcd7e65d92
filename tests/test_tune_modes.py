"""`modes:` in a tuning spec: the shared intent parameters are tuned for every mode compared.

Issue 19 item 5: a fair comparison tunes each mode, not only the MPC. Every tune here runs the
1.0 s scenario of ``tests/data/tune_small.yaml`` on the linear plant.
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from dancempc import config as cfg
from dancempc import tune
from dancempc.cli import main
from dancempc.modes import MODE_SPECIFIC, MODES, reads

DATA = Path(__file__).resolve().parent / "data"
SPEC = DATA / "tune_small.yaml"
SEARCH = {
    "corrector.paper.k1": {"type": "float", "low": 0.0, "high": 1.0},
    "corrector.mpc.w_position": {"type": "log", "low": 5.0, "high": 200.0},
    "intent.admittance.damping_ns_per_m": {"type": "log", "low": 30.0, "high": 600.0},
}


def _spec(tmp_path: Path, **changes: object) -> Path:
    data = yaml.safe_load(SPEC.read_text())
    data["experiments"] = [{"path": str((DATA / "../../experiments/ccl_push.yaml").resolve())}]
    data.update({"search": SEARCH, "modes": list(MODES), "n_trials": 2})
    data.update(changes)
    path = tmp_path / f"spec-{uuid.uuid4().hex[:6]}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_each_mode_gets_the_shared_keys_and_only_its_own_corrector_keys(tmp_path):
    specs = dict(tune.mode_specs(tune.load_spec(_spec(tmp_path))))
    assert list(specs) == list(MODES)
    assert set(specs["paper"].search) == {
        "corrector.paper.k1",
        "intent.admittance.damping_ns_per_m",
    }
    assert set(specs["mpc"].search) == {
        "corrector.mpc.w_position",
        "intent.admittance.damping_ns_per_m",
    }
    # paper_feedback tracks eq. (15)'s offset (k1 of the paper) with the MPC's tracker
    assert set(specs["paper_feedback"].search) == set(SEARCH)
    for mode, spec in specs.items():
        assert spec.set["corrector.mode"] == mode and spec.name == f"tune_small.{mode}"
        assert spec.modes is None and spec.n_trials == 2 and spec.seed == 3


@given(
    key=st.sampled_from(sorted(cfg.ExperimentConfig.model_json_schema()["properties"])).flatmap(
        lambda section: st.from_regex(rf"\A{section}(\.[a-z_]{{1,12}}){{0,2}}\Z")
    )
)
def test_keys_outside_the_corrector_and_solver_are_read_by_every_mode(key):
    """A property over config keys: shared sections are every mode's, the others never are."""
    shared = not any(key == s or key.startswith(s + ".") for s in MODE_SPECIFIC)
    modes_reading = {m for m in MODES if reads(m, key)}
    assert (modes_reading == set(MODES)) == shared, key
    if key.startswith(("solver.", "corrector.mpc.")):
        assert "paper" not in modes_reading  # the paper's corrector has no QP
    if key.startswith("corrector.paper."):
        assert "mpc" not in modes_reading


def test_an_unknown_mode_is_rejected():
    with pytest.raises(ValueError, match="paper, paper_feedback, mpc"):
        reads("fuzzy", "intent.gate.on_force_n")


@pytest.mark.parametrize(
    ("changes", "text"),
    [
        ({"modes": ["paper", "mpcc"]}, "modes.1"),
        ({"modes": ["paper", "paper"]}, "twice"),
        ({"modes": []}, "modes"),
        ({"set": {"duration_s": 1.0, "corrector.mode": "mpc"}}, "corrector.mode"),
        (
            {"search": {"corrector.mpc.w_position": SEARCH["corrector.mpc.w_position"]}},
            "mode 'paper' reads none",
        ),
    ],
)
def test_bad_modes_exit_2_naming_the_problem(tmp_path, capsys, changes, text):
    out = tmp_path / "o"
    assert main(["tune", str(_spec(tmp_path, **changes)), "--out", str(out)]) == 2
    assert text in capsys.readouterr().err
    assert not any(out.rglob("*.journal"))


def test_a_spec_with_modes_runs_one_study_per_mode_and_compares_them(tmp_path, capsys):
    spec_path = _spec(tmp_path)
    out = tmp_path / "tune"
    assert main(["tune", str(spec_path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "modes.json").read_text())["modes"]
    assert list(summary) == list(MODES)
    table = (out / "modes.md").read_text()
    for mode in MODES:
        assert f"=== mode {mode} (study tune_small.{mode}) ===" in printed
        study = json.loads((out / mode / "summary.json").read_text())
        assert study["counts"]["COMPLETE"] == 2
        assert (out / mode / "study.journal").is_file()
        best = cfg.load(out / mode / "best.yaml")
        assert best.corrector.mode == mode  # the tuned experiment runs in its own mode
        assert set(summary[mode]["best_params"]) == {k for k in SEARCH if reads(mode, k)}
        assert summary[mode]["best_values"] == study["best"]["values"]
        assert f"| {mode} | 2 |" in table
    # the same command resumes (nothing to do): same best per mode
    assert main(["tune", str(spec_path), "--out", str(out)]) == 0
    again = json.loads((out / "modes.json").read_text())["modes"]
    assert {m: again[m]["best_values"] for m in MODES} == {
        m: summary[m]["best_values"] for m in MODES
    }


def test_run_tune_refuses_a_spec_with_modes(tmp_path):
    with pytest.raises(tune.TuneSpecError, match="run_tune_modes"):
        tune.run_tune(_spec(tmp_path), tmp_path / "o")


def test_the_shipped_modes_spec_is_valid_for_every_mode():
    """experiments/tune_modes.yaml: every mode's search keys exist in both scenarios."""
    spec = tune.load_spec(Path(__file__).resolve().parents[1] / "experiments" / "tune_modes.yaml")
    assert spec.modes == list(MODES)
    for mode, mode_spec in tune.mode_specs(spec):
        problem = tune.prepare(mode_spec)
        assert problem.names == ["ccl_push", "partner_default"]
        assert all(c.corrector.mode == mode for c in problem.configs({}))


def test_tune_set_reaches_every_trial_and_a_bad_one_exits_2(tmp_path, capsys):
    """`dancempc tune SPEC --set KEY=VALUE`: added to the spec's set: for every experiment."""
    spec_path = _spec(tmp_path, modes=None, n_trials=1, search={"corrector.paper.k1": SEARCH[
        "corrector.paper.k1"]})  # fmt: skip
    out = tmp_path / "tune"
    args = ["tune", str(spec_path), "--out", str(out), "--set", "duration_s=0.5"]
    assert main([*args, "--set", "intent.gate.on_force_n=7"]) == 0
    best = cfg.load(out / "best.yaml")
    assert best.duration_s == 0.5 and best.intent.gate.on_force_n == 7.0
    assert best.corrector.mode == "paper"  # the spec's own set: still applies
    capsys.readouterr()
    bad = tmp_path / "bad"
    assert main(["tune", str(spec_path), "--out", str(bad), "--set", "intent.gate.nope=1"]) == 2
    assert "intent.gate.nope" in capsys.readouterr().err
    assert not bad.exists()
    assert main(["tune", str(spec_path), "--out", str(bad), "--set", "no_equals_sign"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err
