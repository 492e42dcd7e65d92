"""Command-line front end of ``dancempc estimate`` (the library is :mod:`dancempc.estimate`).

This module prints; :mod:`dancempc.estimate` only logs and raises.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from dancempc.errors import DanceMpcError
from dancempc.estimate import ESTIMATOR_KINDS, run_estimate
from dancempc.logs import DEFAULT_CHUNK_SAMPLES, CsvColumns

__all__ = ["add_parser", "cmd_estimate"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``dancempc estimate LOG [--estimator] [--config] [--out]``."""
    p = subparsers.add_parser(
        "estimate",
        help="attitude (roll, pitch, twist) from a recorded IMU log",
        description="Stream a CSV or BROAD HDF5 IMU log through an estimator; write "
        "t_s, roll_rad, pitch_rad, twist_rad, flags as CSV and a PNG figure.",
    )
    p.add_argument("log", help="CSV (header with t_s, gyr_x.., acc_x..) or BROAD .hdf5 log")
    p.add_argument(
        "--estimator",
        choices=list(ESTIMATOR_KINDS),
        default=None,
        help="default: the config's estimator.kind if it sets one, else vqf",
    )
    p.add_argument("--config", default=None, help="YAML: an experiment or an estimator section")
    p.add_argument(
        "--out", default=None, help="angles CSV (default runs/estimate-<log>-<UTC time>.angles.csv)"
    )
    p.add_argument("--no-figure", action="store_true", help="do not write the PNG figure")
    from dancempc.cli import add_set_option

    add_set_option(p, "estimator settings, e.g. --set deadband.roll_rad='0.3 deg'")
    p.add_argument("--force", action="store_true", help="replace an existing angles CSV and figure")
    p.add_argument("--chunk-samples", type=int, default=DEFAULT_CHUNK_SAMPLES)
    p.add_argument("--dt", type=float, default=None, help="nominal sample period [s]")
    p.add_argument("--time-column", default="t_s")
    p.add_argument("--gyro-columns", default="gyr_x,gyr_y,gyr_z", help="x,y,z names")
    p.add_argument("--acc-columns", default="acc_x,acc_y,acc_z", help="x,y,z names")
    p.add_argument("--time-unit", choices=["s", "ms", "us"], default="s")
    p.add_argument("--gyro-unit", choices=["rad/s", "deg/s"], default="rad/s")
    p.add_argument("--acc-unit", choices=["m/s^2", "g"], default="m/s^2")
    p.set_defaults(func=cmd_estimate)
    return p


def _settings(path: str | None, overrides: list[str]) -> Any:
    """The estimator settings from ``--config`` with ``--set`` applied (validated like YAML)."""
    from pydantic import ValidationError

    from dancempc import config as cfg
    from dancempc.cli import parse_overrides
    from dancempc.errors import ConfigError
    from dancempc.estimate import load_estimator_config

    settings = load_estimator_config(path)
    updates = parse_overrides(overrides)
    if not updates:
        return settings
    data = settings.model_dump(mode="python")
    for key, value in updates.items():
        cfg.set_path(data, key.removeprefix("estimator."), value)
    try:
        return type(settings).model_validate(data)
    except ValidationError as error:
        raise ConfigError(cfg._problems(error), "--set") from None


def cmd_estimate(args: argparse.Namespace) -> int:
    """Handler of ``dancempc estimate``; returns the exit code (2 on bad input)."""
    import sys

    gyro_cols = tuple(c.strip() for c in args.gyro_columns.split(","))
    acc_cols = tuple(c.strip() for c in args.acc_columns.split(","))
    if len(gyro_cols) != 3 or len(acc_cols) != 3:
        print(
            "dancempc: error: --gyro-columns and --acc-columns need three comma-separated "
            "names (x,y,z).",
            file=sys.stderr,
        )
        return 2
    if args.chunk_samples < 1:
        print(
            f"dancempc: error: --chunk-samples must be >= 1, got {args.chunk_samples}.",
            file=sys.stderr,
        )
        return 2
    if args.dt is not None and not (math.isfinite(args.dt) and args.dt > 0.0):
        print(
            f"dancempc: error: --dt must be a finite sample period > 0 [s], got {args.dt!r}.",
            file=sys.stderr,
        )
        return 2
    columns = CsvColumns(
        t=args.time_column,
        gyro=gyro_cols,
        acc=acc_cols,
        time_unit=args.time_unit,
        gyro_unit=args.gyro_unit,
        acc_unit=args.acc_unit,
    )
    try:
        settings = _settings(args.config, args.overrides)
        result = run_estimate(
            args.log,
            args.estimator,
            None,
            args.out,
            config=settings,
            columns=columns,
            figure=not args.no_figure,
            chunk_samples=args.chunk_samples,
            dt_s=args.dt,
            force=args.force,
        )
    except (DanceMpcError, OSError) as error:
        message = " ".join(str(error).split())
        print(
            f"dancempc: error: cannot estimate from {args.log}: {message}. Nothing was written.",
            file=sys.stderr,
        )
        return 2
    flagged = ", ".join(f"{k.lower()} {v}" for k, v in result.flag_counts.items() if v) or "none"
    print(
        f"{result.n_samples} samples, {result.estimator} estimator, "
        f"{result.samples_per_s:,.0f} samples/s (estimator), {result.total_s:.2f} s total"
    )
    print(f"flagged samples: {flagged}")
    print(f"angles: {result.out_path}")
    if result.figure_path is not None:
        print(f"figure: {result.figure_path}")
    return 0
