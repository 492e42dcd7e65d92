"""Command-line front end of ``dancempc view`` (the library is :mod:`dancempc.view`)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["add_parser", "cmd_view"]


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0.0 or value > 100.0:
        raise argparse.ArgumentTypeError(f"{value} must be in (0, 100] frames per second")
    return value


def add_parser(subparsers: Any) -> None:
    """Register ``dancempc view RUN_OR_COMPARE_DIR [--out DIR] [--force]``."""
    p = subparsers.add_parser(
        "view",
        help="replay a run or compare directory: top-down MP4/GIF and a 3D MeshCat HTML",
        description="Write topdown.mp4 and topdown.gif (paper and MPC side by side for a compare "
        "directory) and replay3d[_<mode>].html, a self-contained MeshCat scene of "
        "models/dancer.urdf that plays offline in a browser.",
    )
    p.add_argument("run_dir", help="a run directory or a compare directory")
    p.add_argument("--out", default=None, help="output folder (default <run_dir>/view)")
    p.add_argument("--fps", type=_positive_float, default=10.0, help="top-down frames per s")
    p.add_argument("--no-video", action="store_true", help="skip the MP4 and GIF")
    p.add_argument("--no-3d", action="store_true", help="skip the MeshCat HTML")
    p.add_argument("--force", action="store_true", help="replace existing replay files")
    p.set_defaults(func=cmd_view)


def cmd_view(args: argparse.Namespace) -> int:
    """Handler of ``dancempc view``; returns the exit code (2 on bad input)."""
    from dancempc import rundir, view
    from dancempc.cli import _fail

    if args.no_video and args.no_3d:
        return _fail("--no-video and --no-3d together leave nothing to write; give at most one")
    path = Path(args.run_dir)
    if rundir.is_run_dir(path):
        runs = {"run": rundir.read_run(path)}
    elif path.is_dir() and rundir.is_compare_dir(path):
        found = sorted(p for p in path.iterdir() if rundir.is_run_dir(p))
        order = {"paper": 0, "mpc": 1}
        found.sort(key=lambda p: order.get(p.name, 2))
        runs = {p.name: rundir.read_run(p) for p in found}
    else:
        return _fail(
            f"{path} is neither a run directory (config.yaml, timeseries.csv, metrics.json) nor "
            "a compare directory (one run directory per mode and comparison/)"
        )
    out = Path(args.out) if args.out else path / "view"
    if out.exists() and not out.is_dir():
        return _fail(f"output {out}: exists and is not a directory; give a folder")
    htmls = {
        name: out / ("replay3d.html" if len(runs) == 1 else f"replay3d_{name}.html")
        for name in runs
    }
    planned = [] if args.no_video else [out / "topdown.mp4", out / "topdown.gif"]
    planned += [] if args.no_3d else list(htmls.values())
    for target in planned:  # before any work: nothing is overwritten without --force
        rundir.check_output_file(target, (), args.force)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if not args.no_video:
        written += view.write_topdown(runs, out, fps=args.fps)
    if not args.no_3d:
        for name, run in runs.items():
            written.append(view.write_meshcat_html(run, htmls[name]))
    for item in written:
        print(item)
    return 0
