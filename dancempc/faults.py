"""Fault injection driven by the config: sensor faults around the IMU, solver faults in a corrector.

Sensor faults (``imu.fault_*``) wrap the plant's IMU model after calibration (so start-up still
works) and use music time (``t = 0`` at the start of the routine):

- ``fault_bias_step_radps`` from ``fault_bias_step_s``: a gyro bias step (through the model's own
  ``extra_gyro_bias_radps``, so it is saturated and quantised like a real bias);
- ``fault_burst_fraction``: that share of samples lost in bursts of ``fault_burst_samples``
  consecutive samples, as NaN (``fault_burst_kind: nan``) or missing (``drop``);
- ``fault_garbage_fraction``: that share of samples with every value replaced by NaN, +-inf or a
  huge number (1e6 .. 1e300, either sign);
- ``fault_saturation_start_s`` for ``fault_saturation_duration_s``: every axis reads full scale
  (``gyro_range_radps``, ``acc_range_mps2``; default +-2000 deg/s, +-16 g), one sign per axis for
  the whole window, as a hard shove that drives the sensor into its limits;
- ``fault_stuck_start_s`` for ``fault_stuck_duration_s``: the IMU freezes, repeating the last
  reading before the window exactly (new timestamps), as a hung driver does (issue 15).

Solver faults (``safety.inject``) force a status for the ticks of a window: in MPC mode through
the corrector's ``fault_injector`` hook (:mod:`dancempc.correctors.mpc`), so the corrector's own
fallback (shifted plan, then its brake) runs; the paper corrector has no solver, so
:class:`FaultyCorrector` replaces its output by the failed result a naive solver call would give.

Every random draw comes from a stream of its own seeded by ``config.seed`` (both modes of a
comparison see the same faults), drawn every sample whether used or not.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any

import numpy as np

from dancempc.config import CorrectorFaultConfig, ExperimentConfig, ImuConfig, ticks_covering
from dancempc.correctors.base import Corrector, CorrectorInput, CorrectorOutput
from dancempc.correctors.status import SolverStatus
from dancempc.types import ImuSample

__all__ = [
    "FaultyCorrector",
    "FaultyImu",
    "install_corrector_fault",
    "install_sensor_faults",
    "sensor_faults_configured",
    "solver_fault_injector",
    "window_ticks",
]

log = logging.getLogger(__name__)

_FAULT_STREAM = 0xFA017
"""Spawn key of the fault stream (kept apart from the sensor and human streams)."""
_BLOCK = 512
"""Samples' worth of random numbers drawn at a time (20 per sample, used or not)."""


def sensor_faults_configured(config: ImuConfig) -> bool:
    """True if any ``fault_*`` field of the IMU section asks for a fault."""
    return (
        any(v != 0.0 for v in config.fault_bias_step_radps)
        or config.fault_burst_fraction > 0.0
        or config.fault_garbage_fraction > 0.0
        or config.fault_saturation_start_s is not None
        or config.fault_stuck_start_s is not None
    )


class FaultyImu:
    """Wraps an IMU model (``measure(...) -> ImuSample | None``) and adds the configured faults.

    Parameters
    ----------
    inner
        The plant's IMU model.
    config
        The ``imu`` section (its ``fault_*`` fields).
    t0_s
        Plant time of music time 0 [s].
    seed
        The experiment's seed.
    """

    def __init__(self, inner: Any, config: ImuConfig, t0_s: float, seed: int) -> None:
        self.inner = inner
        self.config = config
        self.t0_s = float(t0_s)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), _FAULT_STREAM]))
        self._burst_left = 0
        frac, n = config.fault_burst_fraction, config.fault_burst_samples
        self._burst_start_p = frac / (n * (1.0 - frac)) if frac > 0.0 else 0.0
        self._sat_sign_gyro = np.where(self._rng.random(3) < 0.5, -1.0, 1.0)
        self._sat_sign_acc = np.where(self._rng.random(3) < 0.5, -1.0, 1.0)
        self._bias_on = False
        self._block = np.empty((0, 20))
        self._row = 0
        self._last: ImuSample | None = None
        self.counts = {"burst": 0, "garbage": 0, "saturated": 0, "stuck": 0}
        """Samples affected by each fault so far."""

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def measure(
        self,
        t_s: float,
        gyro_true_radps: np.ndarray,
        acc_true_mps2: np.ndarray,
        base_yaw_rate_radps: float = 0.0,
        base_accel_body_mps2: np.ndarray | None = None,
    ) -> ImuSample | None:
        """The inner model's sample at plant time ``t_s`` [s], with the faults applied."""
        cfg = self.config
        t = t_s - self.t0_s
        if self._row >= len(self._block):
            self._block = self._rng.random((_BLOCK, 20))
            self._row = 0
        draws = self._block[self._row]
        self._row += 1
        u_burst, u_garbage = draws[0], draws[1]
        if not self._bias_on and any(cfg.fault_bias_step_radps) and t >= cfg.fault_bias_step_s:
            self.inner.extra_gyro_bias_radps = np.asarray(cfg.fault_bias_step_radps, float)
            self._bias_on = True
            log.info("fault: gyro bias step %s rad/s at t=%.3f s", cfg.fault_bias_step_radps, t)
        sample = self.inner.measure(
            t_s, gyro_true_radps, acc_true_mps2, base_yaw_rate_radps, base_accel_body_mps2
        )
        in_burst = False
        if self._burst_left > 0:
            self._burst_left -= 1
            in_burst = True
        elif u_burst < self._burst_start_p:
            self._burst_left = cfg.fault_burst_samples - 1
            in_burst = True
        if sample is None:
            return None
        stuck = cfg.fault_stuck_start_s
        if stuck is not None and stuck <= t < stuck + cfg.fault_stuck_duration_s:
            if self._last is not None:
                self.counts["stuck"] += 1
                return replace(  # the odometry fields stay live: only the IMU is frozen
                    self._last,
                    t_s=sample.t_s,
                    base_yaw_rate_radps=sample.base_yaw_rate_radps,
                    base_accel_body_mps2=sample.base_accel_body_mps2,
                )
        else:
            self._last = sample
        start = cfg.fault_saturation_start_s
        if start is not None and start <= t < start + cfg.fault_saturation_duration_s:
            self.counts["saturated"] += 1
            sample = replace(
                sample,
                gyro_radps=self._sat_sign_gyro * self.inner.config.gyro_range_radps,
                acc_mps2=self._sat_sign_acc * self.inner.config.acc_range_mps2,
            )
        if in_burst:
            self.counts["burst"] += 1
            if cfg.fault_burst_kind == "drop":
                return None
            sample = replace(sample, gyro_radps=np.full(3, np.nan), acc_mps2=np.full(3, np.nan))
        if u_garbage < cfg.fault_garbage_fraction:
            self.counts["garbage"] += 1
            kind = (draws[2:8] * 4.0).astype(int)  # NaN, +inf, -inf or a huge number
            huge = np.where(draws[14:20] < 0.5, -1.0, 1.0) * 10.0 ** (6.0 + 294.0 * draws[8:14])
            values = np.choose(
                kind, [np.full(6, np.nan), np.full(6, np.inf), np.full(6, -np.inf), huge]
            )
            sample = replace(sample, gyro_radps=values[:3].copy(), acc_mps2=values[3:].copy())
        return sample


def install_sensor_faults(plant: Any, config: ExperimentConfig, t0_s: float) -> FaultyImu | None:
    """Wrap ``plant.imu`` in a :class:`FaultyImu` if the config asks for sensor faults."""
    if not sensor_faults_configured(config.imu) or not hasattr(plant, "imu"):
        return None
    wrapper = FaultyImu(plant.imu, config.imu, t0_s, config.seed)
    plant.imu = wrapper
    return wrapper


def window_ticks(fault: CorrectorFaultConfig, dt_s: float) -> range:
    """The ticks ``k`` whose music time ``k dt_s`` is in ``[start_s, start_s + duration_s)``.

    At least one (a window shorter than a tick fails the first tick at or after its start).
    Rounding to the nearest tick (half to even) failed a tick before a window starting at half
    a tick (1.01 s at 50 Hz: the tick at 1.00 s).
    """
    first = ticks_covering(fault.start_s, dt_s) if fault.start_s > 0.0 else 0
    end = ticks_covering(fault.start_s + fault.duration_s, dt_s)
    return range(first, max(end, first + 1))


def solver_fault_injector(fault: CorrectorFaultConfig, dt_s: float, time_budget_s: float) -> Any:
    """An MPC ``fault_injector(tick, solution)`` that forces ``fault.status`` in its window.

    - ``primal_infeasible`` / ``dual_infeasible``: not found, no usable (NaN) result;
    - ``max_iter`` / ``time_limit``: not found, the last iterate kept (as OSQP returns it);
    - ``nonfinite``: reported ``solved`` with a NaN result;
    - ``late``: ``solved`` and correct, but the solve took ``time_budget_s + late_by_s``.
    """
    from dancempc.correctors.mpc import nan_solution  # lazily: CasADi only for MPC runs

    ticks = window_ticks(fault, dt_s)

    def inject(tick: int, solution: Any) -> Any:
        if tick not in ticks:
            return None
        kind = fault.status
        if kind in ("primal_infeasible", "dual_infeasible"):
            return nan_solution(
                solution, found=False, status=SolverStatus(kind), raw_status=kind.replace("_", " ")
            )
        if kind in ("max_iter", "time_limit"):
            return replace(solution, found=False, status=SolverStatus(kind), raw_status=kind)
        if kind == "nonfinite":
            return nan_solution(solution)
        return replace(solution, solve_time_s=time_budget_s + fault.late_by_s)

    return inject


class FaultyCorrector:
    """A corrector whose output, in the fault window, is what a failed solve would give.

    ``primal_infeasible``, ``dual_infeasible`` and ``nonfinite``: a NaN command;
    ``max_iter`` and ``time_limit``: the corrector's command under the failure status;
    ``late``: the command is not there in time, so the previous tick's command is reused
    (fallback ``previous_command``) with the late solve time. The paper corrector has no fallback
    of its own, so the safety supervisor is the only line of defence.
    """

    def __init__(
        self, inner: Corrector, fault: CorrectorFaultConfig, dt_s: float, time_budget_s: float
    ) -> None:
        self.inner = inner
        self.fault = fault
        self.dt_s = float(dt_s)
        self.time_budget_s = float(time_budget_s)
        self._ticks = window_ticks(fault, dt_s)
        self.tick = 0
        self._last_cmd = np.zeros(3)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def reset(self, pose0: np.ndarray) -> None:
        """Reset the inner corrector and the tick count."""
        self.inner.reset(pose0)
        self.tick = 0
        self._last_cmd = np.zeros(3)

    def step(self, inp: CorrectorInput) -> CorrectorOutput:
        """The inner corrector's output, replaced by the failure inside the window."""
        out = self.inner.step(inp)
        tick = self.tick
        self.tick += 1
        if tick not in self._ticks:
            self._last_cmd = np.asarray(out.cmd, dtype=float)
            return out
        kind = self.fault.status
        if kind in ("primal_infeasible", "dual_infeasible", "nonfinite"):
            status = SolverStatus.SOLVED if kind == "nonfinite" else SolverStatus(kind)
            return replace(out, cmd=np.full(3, np.nan), status=status)
        if kind == "late":
            return replace(
                out,
                cmd=self._last_cmd.copy(),
                fallback="previous_command",
                solve_time_s=self.time_budget_s + self.fault.late_by_s,
            )
        return replace(out, status=SolverStatus(kind))


def install_corrector_fault(corrector: Any, config: ExperimentConfig) -> Any:
    """Apply ``config.safety.inject``: the MPC's hook if it has one, else a wrapper."""
    fault = config.safety.inject
    if fault is None:
        return corrector
    budget = config.solver.time_budget_s
    if hasattr(corrector, "fault_injector"):
        corrector.fault_injector = solver_fault_injector(fault, config.dt_s, budget)
        return corrector
    return FaultyCorrector(corrector, fault, config.dt_s, budget)
