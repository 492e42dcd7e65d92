"""``dancempc serve``: the controller on a live or recorded robot stream, in real time.

:func:`serve` builds the :class:`~dancempc.controller.Controller` of an experiment, opens the IMU
source and drive sink (:mod:`dancempc.runtime.links`), runs :func:`~dancempc.runtime.loop.run_loop`
and writes the run directory atomically:

- ``config.yaml`` -- the resolved experiment;
- ``timeseries.csv`` -- one row per tick, the controller's columns (``TICK_COLUMNS``; no ground
  truth on a robot);
- ``loop.csv`` -- per tick: ``t_s``, ``tick_time_s``, ``period_s``, ``deadline_miss``,
  ``imu_samples``;
- ``uplink.csv`` -- every packet received, with the tick that consumed it
  (:mod:`dancempc.runtime.replay`; ``replay:`` it to reproduce the run);
- ``log.mcap`` -- the ROS 2 log (:mod:`dancempc.runtime.mcaplog`);
- ``metrics.json`` -- :data:`RUNTIME_METRICS` (tick-time percentiles, deadline misses, packets),
  the link counters, and the controller metrics that need no ground truth.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dancempc import rundir
from dancempc.clock import one_blas_thread
from dancempc.config import ExperimentConfig, dump, ticks_covering
from dancempc.metrics import MetricSpec, limit_violation_ticks, solve_time_stats, track_rms
from dancempc.runtime.links import Uplink, open_controller_links
from dancempc.runtime.loop import LoopResult, run_loop
from dancempc.runtime.mcaplog import write_run_mcap
from dancempc.runtime.pacing import make_pacer
from dancempc.runtime.replay import ReplaySource, UplinkRecorder

__all__ = ["RUNTIME_METRICS", "ServeRun", "loop_metrics", "serve"]

log = logging.getLogger(__name__)

RUNTIME_METRICS: tuple[MetricSpec, ...] = (
    MetricSpec("ticks", "ticks", "control ticks run", "none"),
    MetricSpec("tick_time_median_s", "s", "median tick time (read, tick, send)", "lower"),
    MetricSpec("tick_time_p99_s", "s", "99th percentile tick time", "lower"),
    MetricSpec("tick_time_max_s", "s", "largest tick time", "lower"),
    MetricSpec(
        "deadline_misses", "ticks", "ticks whose command was sent after their slot", "lower"
    ),
    MetricSpec("deadline_miss_fraction", "1", "deadline_misses / ticks", "lower"),
    MetricSpec("period_median_s", "s", "median wall time between tick starts", "none"),
    MetricSpec("period_p99_s", "s", "99th percentile wall time between tick starts", "lower"),
    MetricSpec("music_lag_s", "s", "wall time of the run minus its music time", "closer_to_zero"),
    MetricSpec("imu_samples", "samples", "IMU samples observed after calibration", "none"),
    MetricSpec("ticks_without_imu", "ticks", "ticks that read no IMU sample", "lower"),
    MetricSpec("malformed_packets", "packets", "packets dropped as malformed", "lower"),
    MetricSpec("lost_packets", "packets", "packets missing from the sequence numbers", "lower"),
    MetricSpec("commands_sent", "packets", "commands the drive sink sent", "none"),
    MetricSpec("calibration_wall_s", "s", "wall time of the calibration", "lower"),
)
"""The loop's keys of a served run's ``metrics.json`` (its link counters follow under ``link``)."""


def _pct(values: Sequence[float], q: float) -> float:
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else math.nan


def loop_metrics(result: LoopResult, dt_s: float) -> dict[str, Any]:
    """The timing part of :data:`RUNTIME_METRICS` from a loop result."""
    n = result.n_ticks
    misses = int(np.sum(result.deadline_miss))
    return {
        "ticks": n,
        "tick_time_median_s": _pct(result.tick_time_s, 50),
        "tick_time_p99_s": _pct(result.tick_time_s, 99),
        "tick_time_max_s": float(max(result.tick_time_s, default=math.nan)),
        "deadline_misses": misses,
        "deadline_miss_fraction": misses / n if n else math.nan,
        "period_median_s": _pct(result.period_s, 50),
        "period_p99_s": _pct(result.period_s, 99),
        "music_lag_s": result.wall_s - n * dt_s,
        "imu_samples": int(np.sum(result.samples_per_tick)),
        "ticks_without_imu": int(np.sum(np.asarray(result.samples_per_tick) == 0)),
        "calibration_wall_s": result.calibration_wall_s,
    }


def _control_metrics(data: dict[str, np.ndarray]) -> dict[str, Any]:
    """Controller metrics that need no ground truth."""
    from dancempc import safety

    median, p99, worst = solve_time_stats(data["solve_time_s"])
    states = [str(s) for s in data["safety_state"]]
    return {
        "track_rms_m": track_rms(data["x_m"], data["y_m"], data["x_des_m"], data["y_des_m"]),
        "wheel_speed_ratio_max": float(np.max(data["wheel_speed_ratio_max"], initial=0.0)),
        "accel_ratio_max": float(np.max(data["wheel_accel_ratio_max"], initial=0.0)),
        "limit_violation_ticks": limit_violation_ticks(
            data["wheel_speed_ratio_max"], data["wheel_accel_ratio_max"]
        ),
        "solve_time_median_s": median,
        "solve_time_p99_s": p99,
        "solve_time_max_s": worst,
        "fallbacks": int(sum(bool(f) for f in data["fallback"])),
        "safety_stops": safety.stop_count(states),
        "safety_interventions": safety.intervention_count(states),
    }


@dataclass
class ServeRun:
    """A finished served run.

    Attributes
    ----------
    out_dir
        The run directory.
    metrics
        What ``metrics.json`` holds.
    data
        The ``timeseries.csv`` columns.
    loop
        The loop's timing record.
    """

    out_dir: Path
    metrics: dict[str, Any]
    data: dict[str, np.ndarray]
    loop: LoopResult


def serve(
    config: ExperimentConfig,
    imu_uri: str,
    drive_uri: str,
    out_dir: str | Path,
    *,
    duration_s: float | None = None,
    speed: float = 1.0,
    pacer_kind: str = "grid",
    calibration_timeout_s: float = 10.0,
    imu_wait_s: float = 60.0,
    on_ready: Callable[[Uplink, Any], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> ServeRun:
    """Serve the experiment's controller on a robot (module docstring).

    Parameters
    ----------
    config
        The experiment (``control.rate_hz``, the routine, the controller's settings).
    imu_uri, drive_uri
        The IMU source and drive sink (:func:`~dancempc.runtime.links.parse_uri`).
    out_dir
        The run directory to create (must not exist or be empty).
    duration_s
        Music time to run [s]; default ``config.duration_s`` or the routine's length (a replay of
        ``uplink.csv`` stops at the last tick the recorded run read).
    speed
        Pacing: the loop runs ``speed`` times faster than real time; ``inf``: as fast as possible.
    pacer_kind
        ``grid`` or ``rate-limiter`` (:mod:`dancempc.runtime.pacing`).
    calibration_timeout_s
        Wall time allowed for calibration from the first IMU sample [s].
    imu_wait_s
        Wall time allowed for the first IMU sample [s].
    on_ready
        Called with the source and sink once they are open (the CLI prints the bound address).
    clock
        Wall clock for the timing statistics.
    """
    from dancempc import controller as ctl

    out_dir = Path(out_dir)
    dt = config.dt_s
    pacer = make_pacer(pacer_kind, dt, speed)
    controller = ctl.Controller(config, ctl.plant_model(config))
    columns = [c.name for c in ctl.TICK_COLUMNS]
    if duration_s is None:
        duration_s = (
            config.duration_s if config.duration_s is not None else controller.reference.duration_s
        )
    n_ticks = ticks_covering(duration_s, dt)
    source, sink = open_controller_links(imu_uri, drive_uri, dt)
    try:
        if on_ready is not None:
            on_ready(source, sink)
        if isinstance(source, ReplaySource) and source.recorded:
            last = source.last_tick if source.last_tick is not None else -1
            n_ticks = min(n_ticks, last + 1)
        with rundir.atomic_directory(out_dir) as tmp:
            (tmp / "config.yaml").write_text(dump(config))
            recorder = UplinkRecorder(tmp / "uplink.csv")
            source.recorder = recorder
            result = LoopResult()
            try:
                with one_blas_thread():  # the loop's small products on its own thread
                    run_loop(
                        controller, source, sink, n_ticks, dt,
                        lambda command: ctl.record_row(command.record),
                        pacer=pacer, clock=clock, pose0=controller.reference.start_pose,
                        calibration_timeout_s=calibration_timeout_s, imu_wait_s=imu_wait_s,
                        result=result,
                    )  # fmt: skip
            finally:
                recorder.close(last_tick=result.n_ticks - 1)
            data = _columns(columns, result.rows)
            rundir.write_timeseries(tmp / "timeseries.csv", data)
            loop = {
                "t_s": np.arange(result.n_ticks) * dt,
                "tick_time_s": np.asarray(result.tick_time_s, dtype=float),
                "period_s": np.asarray(result.period_s, dtype=float),
                "deadline_miss": np.asarray(result.deadline_miss, dtype=float),
                "imu_samples": np.asarray(result.samples_per_tick, dtype=float),
            }
            rundir.write_timeseries(tmp / "loop.csv", loop)
            write_run_mcap(
                tmp / "log.mcap", data,
                {"experiment": config.name, "mode": config.corrector.mode, "imu": imu_uri,
                 "drive": drive_uri},
                epoch_s=result.epoch_s, imu=result.imu_samples,
                loop={k: v for k, v in loop.items() if k != "t_s"},
            )  # fmt: skip
            metrics = loop_metrics(result, dt)
            stats = source.stats.as_dict()
            metrics["malformed_packets"] = stats["malformed_total"]
            metrics["lost_packets"] = stats["lost"]
            metrics["commands_sent"] = int(getattr(sink, "sent", 0))
            metrics["interrupted"] = result.interrupted
            metrics["link"] = {"imu": imu_uri, "drive": drive_uri, **stats}
            if result.n_ticks:
                metrics.update(_control_metrics(data))
            metrics["safety_events"] = [
                {"t_s": e.t_s, "reason": e.reason, "detail": e.detail} for e in controller.events
            ]
            rundir.write_json(tmp / "metrics.json", metrics)
    finally:
        source.close()
        sink.close()
    log.info("served %d ticks into %s", result.n_ticks, out_dir)
    return ServeRun(out_dir=out_dir, metrics=metrics, data=data, loop=result)


def _columns(names: Sequence[str], rows: list[Sequence[Any]]) -> dict[str, np.ndarray]:
    out = {}
    for i, name in enumerate(names):
        values = [r[i] for r in rows]
        is_text = bool(values) and isinstance(values[0], str)
        out[name] = np.asarray(values, dtype=object if is_text else float)
    return out
