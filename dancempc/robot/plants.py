"""Building the plant an experiment selects (``plant.kind``), and a model of it for a robot."""

from __future__ import annotations

import numpy as np

from dancempc.config import ExperimentConfig
from dancempc.robot.base import Plant

__all__ = ["make_plant", "plant_model"]


def make_plant(config: ExperimentConfig, rng: np.random.Generator) -> Plant:
    """Build the plant the experiment selects (``rng`` draws its sensor noise)."""
    if config.plant.kind == "linear":
        from dancempc.robot.linear import LinearPlant

        return LinearPlant(config, rng)
    from dancempc.robot.model import PinocchioPlant

    return PinocchioPlant(config, rng)


def plant_model(config: ExperimentConfig) -> Plant:
    """The experiment's plant as a model only, for ``Controller(config, plant_model(config))``.

    On a robot only its ``linearize()`` is used, which depends on the robot's parameters, not on
    any random draw.
    """
    return make_plant(config, np.random.default_rng(0))
