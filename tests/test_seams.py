"""The typed seams: the backend registry, the one solver-status vocabulary, the safety input."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import typing
from pathlib import Path

import pytest

from dancempc import config as cfg
from dancempc import safety
from dancempc.correctors import registry
from dancempc.correctors.mpc import resolve_heading
from dancempc.correctors.status import SolverStatus

REPO = Path(__file__).resolve().parents[1]
BACKENDS_DIR = REPO / "dancempc" / "correctors" / "backends"
BACKEND_FILES = sorted(p for p in BACKENDS_DIR.glob("*_.py") if not p.name.startswith("__"))
"""One file per solver (``osqp_.py``, ...)."""


def imported_modules(path: Path) -> set[str]:
    """The dancempc modules a file imports (``import`` statements anywhere in it)."""
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return {n for n in names if n.startswith("dancempc")}


def test_config_accepts_exactly_the_registry_names():
    field = cfg.SolverConfig.model_fields["backend"]
    assert typing.get_args(field.annotation) == registry.BACKEND_NAMES
    assert field.default == registry.BACKENDS[0].name


@pytest.mark.parametrize("spec", registry.BACKENDS, ids=lambda s: s.name)
def test_every_registered_backend_resolves_to_a_class(spec):
    module_name, _, class_name = spec.target.partition(":")
    module = importlib.import_module(module_name)
    backend_class = getattr(module, class_name)
    assert callable(getattr(backend_class, "solve", None))
    assert callable(getattr(backend_class, "reset", None))


def test_unknown_backend_is_named_in_the_error():
    with pytest.raises(KeyError, match="known: \\['daqp', 'osqp'"):
        registry.backend_spec("gurobi")


def test_no_import_circle_between_the_registry_and_the_backends():
    """The registry names the backend modules (make_backend imports them by that name);
    base.py imports none of them; no backend module imports the registry."""
    backend_modules = {f"dancempc.correctors.backends.{p.stem}" for p in BACKEND_FILES}
    assert backend_modules
    assert not imported_modules(BACKENDS_DIR / "base.py") & backend_modules
    for path in BACKEND_FILES:
        assert "dancempc.correctors.registry" not in imported_modules(path), path
    # the registry is a leaf: config takes the names from it
    assert imported_modules(REPO / "dancempc" / "correctors" / "registry.py") == set()


@pytest.mark.parametrize("spec", registry.BACKENDS, ids=lambda s: s.name)
def test_auto_heading_follows_the_registry(spec):
    solver = cfg.SolverConfig(backend=spec.name)
    expected = "frozen" if spec.constant_matrices else "plan"
    assert resolve_heading(cfg.MpcConfig(heading_linearisation="auto"), solver) == expected


@pytest.mark.parametrize("module", ["osqp_", "daqp_"], ids=lambda m: m.removesuffix("_"))
def test_backend_status_maps_use_the_shared_vocabulary(module):
    status_map = importlib.import_module(f"dancempc.correctors.backends.{module}")._STATUS
    assert all(isinstance(s, SolverStatus) for s in status_map.values())


def test_status_vocabulary():
    """ok: a fresh decision (safety); usable: a solve the MPC may use; anything unknown fails."""
    assert {s for s in SolverStatus if s.ok} == {
        SolverStatus.NONE,
        SolverStatus.SOLVED,
        SolverStatus.SOLVED_INACCURATE,
    }
    assert {s for s in SolverStatus if s.usable} == {
        SolverStatus.SOLVED,
        SolverStatus.SOLVED_INACCURATE,
    }
    for s in SolverStatus:
        assert SolverStatus.parse(s.value) is s
        assert SolverStatus.parse(f" {s.value.upper().replace('_', ' ')} ") is s
        assert str(s) == s.value  # what the log holds
    assert SolverStatus.parse("no such status") is SolverStatus.ERROR
    # every fault a config can inject that is a status is one of the vocabulary
    kinds = typing.get_args(cfg.CorrectorFaultConfig.model_fields["status"].annotation)
    assert {k for k in kinds if k not in ("nonfinite", "late")} <= {s.value for s in SolverStatus}


def test_safety_input_is_the_supervisors_whole_input():
    """step() takes one SafetyInput; each rule of the module docstring is its own method."""
    fields = [f.name for f in dataclasses.fields(safety.SafetyInput)]
    assert fields[:3] == ["t_s", "theta_rad", "cmd_world"]
    for rule in ("_rule_command", "_rule_force", "_rule_estimator", "_rule_speed", "_rule_wheels"):
        assert callable(getattr(safety.SafetySupervisor, rule))


def test_external_fault_signs_count_as_estimator_faults():
    from dancempc.config import DriveConfig, SafetyConfig
    from dancempc.robot.drive import Drive

    sup = safety.SafetySupervisor(SafetyConfig(), Drive(DriveConfig()), 0.02)
    quiet = sup.step(safety.SafetyInput(0.0, 0.0, (0.0, 0.0, 0.0)))
    assert "estimator_fault" not in quiet.reasons
    sup.observe_sample(0)
    flagged = sup.step(safety.SafetyInput(0.02, 0.0, (0.0, 0.0, 0.0), fault_signs=("stuck",)))
    assert "estimator_fault" in flagged.reasons and flagged.mode == "reduced"
    assert any("stuck" in e.detail for e in sup.events)
