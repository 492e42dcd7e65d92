"""Shared fixtures: experiment loading and cached closed-loop runs."""

from __future__ import annotations

from functools import cache
from pathlib import Path
from typing import Any

import pytest

from dancempc import config as cfg
from dancempc.config import ExperimentConfig

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = REPO / "experiments"


def experiment(name: str, **updates: Any) -> ExperimentConfig:
    """Load ``experiments/<name>.yaml`` with dotted-key updates applied."""
    config = cfg.load(EXPERIMENTS / f"{name}.yaml")
    return config.with_updates(updates) if updates else config


@cache
def cached_run(name: str, items: tuple[tuple[str, Any], ...] = ()) -> Any:
    """Run an experiment once per session for each distinct set of updates."""
    from dancempc import simulate

    return simulate.run(experiment(name, **dict(items)))


@pytest.fixture
def repo() -> Path:
    return REPO
