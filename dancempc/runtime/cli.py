"""Command line of the runtime: ``dancempc sim-robot`` (only this prints)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "cmd_sim_robot"]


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


def cmd_sim_robot(args: argparse.Namespace) -> int:
    """``dancempc sim-robot CONFIG --imu-to URI --drive-from URI [--duration S] [--out DIR]``."""
    from dancempc import rundir
    from dancempc.cli import _load_config
    from dancempc.runtime.links import open_robot_link
    from dancempc.runtime.simrobot import run_sim_robot

    experiment = _load_config(args.experiment, None, None)
    out = Path(args.out) if args.out else None
    if out is not None and out.exists() and any(out.iterdir()):
        raise FileExistsError(f"output directory {out} exists and is not empty")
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
    """Register ``sim-robot``."""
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
