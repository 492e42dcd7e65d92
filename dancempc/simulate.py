"""The closed-loop runner: ``run(config) -> Run`` = plant + human + controller + log.

The controller (:class:`dancempc.controller.Controller`) is the one a robot runs; here the plant
(Pinocchio or linear) stands in for the robot and a scripted or reactive human pushes it. One
control tick (period ``dt = 1 / control.rate_hz``) at music time ``t_k = k dt``:

1. the human's force on the handle at ``t_k`` from the plant's state;
2. ``controller.tick(t_k, odometry)``: the estimate of the samples of the previous tick ->
   relative angles (10) -> dead-band (11) -> force map (12) -> state judgement -> admittance
   (13) -> corrector (paper or MPC) -> safety supervisor (:mod:`dancempc.safety`); its
   :class:`~dancempc.controller.TickRecord` and the plant's ground truth are logged;
3. the plant advances one tick under the command and the person's force; its IMU samples go to
   ``controller.observe``.

Before ``t = 0`` the robot stands still and untouched while the controller calibrates
(:meth:`~dancempc.controller.Controller.calibrate`). All randomness comes from ``config.seed``:
the sensor and the human draw from their own streams, so both modes of a comparison see
bit-identical noise and input.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dancempc import clock, faults, variability
from dancempc.config import ExperimentConfig, ticks_covering
from dancempc.controller import (
    STRING_FIELDS,
    Column,
    Controller,
    TickRecord,
    column_field,
    columns_of,
    make_corrector,
)
from dancempc.correctors.base import Corrector
from dancempc.detectors import DivergenceDetector
from dancempc.errors import DanceMpcError, DivergenceError
from dancempc.human import make_human
from dancempc.reference import Reference
from dancempc.robot.plants import make_plant
from dancempc.types import BaseState

__all__ = [
    "COLUMNS",
    "LAYOUT",
    "Run",
    "RunLog",
    "STRING_COLUMNS",
    "TruthRecord",
    "corrected_waypoints",
    "make_corrector",
    "make_plant",
    "preload",
    "run",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TruthRecord:
    """The simulation's ground truth at one tick, logged beside the controller's record."""

    torso_rad: np.ndarray = column_field(
        "roll_true_rad pitch_true_rad twist_true_rad", "rad", "true torso angles (plant)"
    )
    human_force: np.ndarray = column_field(
        "human_force_x_n human_force_y_n human_torque_z_nm",
        "N N N*m",
        "the person's true handle force, body",
    )


_TRUTH_AFTER = {"relative": "torso_rad", "force_accepted": "human_force"}
"""Where the ground truth goes among the controller's fields (the order of timeseries.csv)."""
_SOURCES: dict[str, dict[str, tuple[Column, ...]]] = {
    "tick": dict(columns_of(TickRecord)),
    "truth": dict(columns_of(TruthRecord)),
}
LAYOUT: tuple[tuple[str, str], ...] = tuple(
    pair
    for name in _SOURCES["tick"]
    for pair in (
        (("tick", name), ("truth", _TRUTH_AFTER[name]))
        if name in _TRUTH_AFTER
        else (("tick", name),)
    )
)
"""``(record, field)`` pairs in the order of ``timeseries.csv``; record ``tick`` or ``truth``."""
COLUMNS: tuple[str, ...] = tuple(c.name for src, f in LAYOUT for c in _SOURCES[src][f])
"""Columns of ``timeseries.csv``; the suffix of each name is its unit."""
STRING_COLUMNS: tuple[str, ...] = tuple(
    c.name for src, f in LAYOUT if f in STRING_FIELDS for c in _SOURCES[src][f]
)
"""Columns of :data:`COLUMNS` that hold strings."""


class RunLog:
    """The per-tick records of a run, turned into one array per column at the end."""

    def __init__(self) -> None:
        self.ticks: list[TickRecord] = []
        self.truth: list[TruthRecord] = []

    def append(self, tick: TickRecord, truth: TruthRecord) -> None:
        """Log one tick."""
        self.ticks.append(tick)
        self.truth.append(truth)

    def arrays(self) -> dict[str, np.ndarray]:
        """One array per column of :data:`COLUMNS` (texts as object arrays of ``str``)."""
        rows: dict[str, list[Any]] = {"tick": self.ticks, "truth": self.truth}
        out: dict[str, np.ndarray] = {}
        for src, name in LAYOUT:
            cols = _SOURCES[src][name]
            values = [getattr(r, name) for r in rows[src]]
            if len(cols) > 1:
                block = np.array(values, dtype=float).reshape(len(values), len(cols))
                for i, col in enumerate(cols):
                    out[col.name] = block[:, i].copy()
            elif name in STRING_FIELDS:
                out[cols[0].name] = np.asarray([str(v) for v in values], dtype=object)
            else:
                out[cols[0].name] = np.asarray(values, dtype=float)
        return out


@dataclass
class Run:
    """The result of one closed-loop run.

    Attributes
    ----------
    config
        The resolved experiment configuration.
    data
        One array per column of :data:`COLUMNS` (one entry per control tick); ``solver_status``
        and ``fallback`` hold strings.
    reference
        The music-timed reference.
    waypoints_corrected
        (M, 3) waypoints after the run's final correction (eq. 15; paper mode), else the desired.
    wall_time_s
        Wall-clock time the run took [s].
    extras
        Anything else worth keeping (counts, notes).
    """

    config: ExperimentConfig
    data: dict[str, np.ndarray]
    reference: Reference
    waypoints_corrected: np.ndarray
    wall_time_s: float
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def mode(self) -> str:
        """The corrector mode that ran."""
        return self.config.corrector.mode

    def __getitem__(self, column: str) -> np.ndarray:
        return self.data[column]


def corrected_waypoints(reference: Reference, data: dict[str, np.ndarray]) -> np.ndarray:
    """Eq. (15): waypoint i shifted by the deviation (ref - desired) accumulated before it."""
    offset = np.column_stack(
        [data[f"{a}_ref_{u}"] - data[f"{a}_des_{u}"] for a, u in (("x", "m"), ("y", "m"))]
        + [data["theta_ref_rad"] - data["theta_des_rad"]]
    )
    waypoints = reference.waypoints.copy()
    if len(data["t_s"]):
        for axis in range(3):
            waypoints[:, axis] += np.interp(
                reference.waypoint_times_s, data["t_s"], offset[:, axis]
            )
    return waypoints


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    sensor, human = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(sensor), np.random.default_rng(human)


def preload(experiments: Iterable[ExperimentConfig]) -> list[str]:
    """Import the modules that :func:`run` of these experiments loads lazily; their names.

    The plant's module (Pinocchio's is 0.1-0.2 s to import), the MPC corrector and its QP
    backend for the modes that build one, the partner impedance's Kalman filter (filterpy) for
    the experiments that follow a partner with it, and the MCAP writer of the run directory.
    A process that forks workers for several runs (``dancempc compare``) imports them once
    before the fork instead of once in every worker.
    """
    import importlib

    from dancempc.correctors.registry import backend_spec
    from dancempc.modes import reads

    # the run directory's writers (rundir imports them when it writes)
    names = ["dancempc.outcome", "dancempc.provenance", "dancempc.runtime.mcaplog"]
    names += ["mcap.writer", "mcap.well_known"]
    for config in experiments:
        if config.plant.kind == "linear":
            names.append("dancempc.robot.linear")
        else:
            names += ["dancempc.robot.model", "dancempc.robot.pinocchio_plant"]
        if reads(config.corrector.mode, "corrector.mpc.horizon"):
            names += ["dancempc.correctors.mpc", "dancempc.correctors.formcache"]
            names.append(backend_spec(config.solver.backend).target.partition(":")[0])
        following = config.intent.following
        if following.enabled and following.impedance_estimator == "kalman":
            from dancempc.following import KALMAN_IMPORTS

            names += KALMAN_IMPORTS
    names = list(dict.fromkeys(names))
    for name in names:
        importlib.import_module(name)
    return names


def run(
    config: ExperimentConfig,
    progress: Callable[[int, int], None] | None = None,
    corrector: Corrector | None = None,
) -> Run:
    """Simulate one experiment in closed loop.

    Parameters
    ----------
    config
        A validated experiment.
    progress
        Called as ``progress(tick, n_ticks)`` now and then (for a progress bar).
    corrector
        Use this corrector instead of building the one the config names (tests, fault injection).

    BLAS runs on this thread alone meanwhile (:func:`~dancempc.clock.one_blas_thread`), so a
    solve's measured time is its own work whatever else the machine runs, and the entry point
    (``run``, ``compare``, a campaign) does not change which solves are late.
    """
    with clock.one_blas_thread():
        return _run(config, progress, corrector)


def _run(
    config: ExperimentConfig,
    progress: Callable[[int, int], None] | None,
    corrector: Corrector | None,
) -> Run:
    """:func:`run`'s loop."""
    wall0 = time.perf_counter()
    config = variability.resolve(config)
    dt = config.dt_s
    sensor_rng, _human_rng = _streams(config.seed)
    plant = make_plant(config, sensor_rng)
    controller = Controller(config, plant, corrector)
    reference = controller.reference
    duration = config.duration_s if config.duration_s is not None else reference.duration_s
    n_ticks = ticks_covering(duration, dt)
    human = make_human(config.human, reference)
    plant.reset(reference.start_pose)

    # Calibration pre-roll, still and untouched (gyro offset, then the attitude baseline).
    zero = np.zeros(3)
    for _ in range(20 * config.estimator.calibration_samples + 100):
        if controller.calibrate(plant.step(zero, zero, dt)):
            break
    if not controller.calibrated:
        raise DanceMpcError("calibration did not complete: the IMU delivered too few samples")
    plant_t0 = plant.state.t_s
    faults.install_sensor_faults(plant, config, plant_t0)  # imu.fault_* (issue 8)

    divergence = DivergenceDetector(config.safety.detectors)  # issue 15
    records = RunLog()
    every = max(1, n_ticks // 50)
    for k in range(n_ticks):
        t = k * dt
        state = plant.state
        true_force = human.force_body(t, state)
        command = controller.tick(t, BaseState(state.pose, state.velocity, state.accel))
        records.append(command.record, TruthRecord(state.torso_rad, true_force))
        for sample in plant.step(command.velocity_world, true_force, dt):
            controller.observe(sample)
        after = plant.state
        diverged = divergence.check(after.pose, after.velocity, after.torso_rad)
        if config.safety.detectors.enabled and diverged is not None:
            log.error("run %s: the plant diverged at t=%.3f s: %s", config.name, t + dt, diverged)
            raise DivergenceError(t + dt, diverged)
        if progress is not None and (k % every == 0 or k == n_ticks - 1):
            progress(k + 1, n_ticks)

    arrays = records.arrays()
    waypoints = corrected_waypoints(reference, arrays)
    wall = time.perf_counter() - wall0
    log.info("run %s (%s): %d ticks in %.2f s", config.name, config.corrector.mode, n_ticks, wall)
    return Run(
        config=config,
        data=arrays,
        reference=reference,
        waypoints_corrected=waypoints,
        wall_time_s=wall,
        extras={
            "plant_time_at_start_s": plant_t0,
            "n_ticks": n_ticks,
            "safety_events": controller.events,
        },
    )
