"""Command line of the runtime: ``dancempc serve`` and ``dancempc sim-robot`` (only this prints)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from dancempc.modes import MODES

__all__ = ["add_parser", "cmd_serve", "cmd_sim_robot"]


def _speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"speed must be a number > 0 or inf, got {text!r}"
        ) from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError(
            f"speed must be > 0 (inf: as fast as possible), got {text}"
        )
    return value


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text}")
    return value


def _print_metrics(metrics: dict[str, Any]) -> None:
    from dancempc.runtime.serve import RUNTIME_METRICS

    width = max(len(m.name) for m in RUNTIME_METRICS)
    for spec in RUNTIME_METRICS:
        value = metrics.get(spec.name)
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{spec.name.ljust(width)}  {text} {spec.unit}")


def cmd_serve(args: argparse.Namespace) -> int:
    """``dancempc serve CONFIG --imu URI --drive URI [--mode M] [--duration S] [--out DIR]``."""
    from dancempc import rundir
    from dancempc.cli import _load_config
    from dancempc.runtime.serve import serve

    experiment = _load_config(args.experiment, args.mode, None)
    out = (
        Path(args.out)
        if args.out
        else rundir.default_run_dir(experiment.name, f"serve-{experiment.corrector.mode}")
    )

    def ready(source: Any, sink: Any) -> None:
        transport = getattr(source, "transport", None)
        where = getattr(transport, "local_uri", None) or source.uri
        print(f"imu: listening on {where}", flush=True)
        print(f"drive: {sink.uri}", flush=True)

    result = serve(
        experiment,
        args.imu,
        args.drive,
        out,
        duration_s=args.duration,
        speed=args.speed,
        pacer_kind=args.pacer,
        calibration_timeout_s=args.calibration_timeout,
        imu_wait_s=args.imu_wait,
        on_ready=ready,
    )
    _print_metrics(result.metrics)
    if result.metrics.get("interrupted"):
        print("interrupted: the run directory holds the ticks run so far")
    print(f"\nrun directory: {out}")
    return 0


def cmd_sim_robot(args: argparse.Namespace) -> int:
    """``dancempc sim-robot CONFIG --imu-to URI --drive-from URI [--duration S] [--out DIR]``."""
    from dancempc import rundir
    from dancempc.cli import _load_config
    from dancempc.runtime.links import open_robot_link
    from dancempc.runtime.simrobot import run_sim_robot

    experiment = _load_config(args.experiment, None, None)
    # checked before the robot starts: a refused --out (a file, a link, not empty) loses nothing
    out = rundir.check_output_dir(args.out) if args.out else None
    link = open_robot_link(args.imu_to, args.drive_from)
    transport = link.transport
    print(f"drive: listening on {getattr(transport, 'local_uri', args.drive_from)}", flush=True)
    try:
        result = run_sim_robot(
            experiment, link, args.duration, command_timeout_s=args.command_timeout
        )
    finally:
        link.close()
    summary = result.summary()
    if out is not None:
        with rundir.atomic_directory(out) as tmp:
            rundir.write_timeseries(tmp / "robot.csv", result.data)
            rundir.write_json(tmp / "summary.json", summary)
    print(json.dumps(summary))
    return 0


def add_parser(sub: Any) -> None:
    """Register ``serve`` and ``sim-robot``."""
    from dancempc.runtime.pacing import PACERS

    p = sub.add_parser(
        "serve",
        help="run the controller in real time on a robot (or a recorded stream)",
        description="Run the controller in real time: IMU in, velocity commands out "
        "(docs/hardware.md). URIs: udp://HOST:PORT, serial:///dev/ttyX?baud=N, replay:PATH "
        "(IMU only), reply: and null: (drive only).",
    )
    p.add_argument("experiment", help="experiment YAML (rates, routine, controller)")
    p.add_argument("--mode", choices=list(MODES), default=None, help="override the mode")
    p.add_argument("--imu", required=True, help="IMU source URI")
    p.add_argument("--drive", required=True, help="drive sink URI")
    p.add_argument(
        "--duration", type=_positive, default=None, help="music time to run [s] (default: routine)"
    )
    p.add_argument("--out", default=None, help="run directory (default runs/<name>-serve-...)")
    p.add_argument(
        "--speed", type=_speed, default=1.0,
        help="pace at this multiple of real time (inf: as fast as possible; for replay)",
    )  # fmt: skip
    p.add_argument("--pacer", choices=PACERS, default="grid", help="how ticks are scheduled")
    p.add_argument(
        "--calibration-timeout", type=_positive, default=10.0,
        help="wall time allowed for the calibration, from the first IMU sample [s]",
    )  # fmt: skip
    p.add_argument(
        "--imu-wait", type=_positive, default=60.0,
        help="wall time allowed for the first IMU sample to arrive [s]",
    )  # fmt: skip
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser(
        "sim-robot",
        help="the simulated robot in real time, speaking the wire protocol",
        description="The experiment's plant and human in real time, as a robot on the wire "
        "(docs/hardware.md): IMU and odometry to --imu-to, commands from --drive-from.",
    )
    p.add_argument("experiment", help="experiment YAML (plant, human, rates)")
    p.add_argument("--imu-to", required=True, help="where to send IMU/odometry (URI)")
    p.add_argument("--drive-from", required=True, help="where commands arrive (URI)")
    p.add_argument("--duration", type=_positive, default=30.0, help="robot time to run [s]")
    p.add_argument(
        "--command-timeout", type=_positive, default=0.2,
        help="no command this long -> the robot drives zero velocity [s]",
    )  # fmt: skip
    p.add_argument("--out", default=None, help="write robot.csv and summary.json here")
    p.set_defaults(func=cmd_sim_robot)


if __name__ == "__main__":  # pragma: no cover
    from dancempc.cli import main

    sys.exit(main())
