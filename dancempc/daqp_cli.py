"""``dancempc daqp-sources fetch|check``: DAQP's C sources for the native DAQP call.

This module prints; :mod:`dancempc.correctors.backends.daqp_native` only logs and raises.
``make`` runs ``dancempc daqp-sources fetch`` (best effort) when it installs the package.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

__all__ = ["add_parser", "cmd_daqp_sources"]


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``dancempc daqp-sources {fetch,check}``."""
    p = subparsers.add_parser(
        "daqp-sources",
        help="fetch DAQP's C sources (solver.daqp_call: native) or build the native library",
        description="fetch: download the installed daqp version's source distribution with pip "
        "and unpack its C sources; check: compile (or find in the cache) the native DAQP "
        "library. Prints the directory or the library.",
    )
    p.add_argument("action", choices=["fetch", "check"])
    p.set_defaults(func=cmd_daqp_sources)
    return p


def cmd_daqp_sources(args: argparse.Namespace) -> int:
    """Run the action; exit 1 (and say why) if it fails."""
    from dancempc.cli import EXIT_FAILURE, EXIT_OK
    from dancempc.correctors.backends.daqp_native import fetch_sources, native_library

    try:
        print(fetch_sources() if args.action == "fetch" else native_library())
    except RuntimeError as error:
        print(f"dancempc daqp-sources {args.action}: {error}", file=sys.stderr)
        return EXIT_FAILURE
    return EXIT_OK
