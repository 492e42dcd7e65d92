"""Where a result came from: package version, git commit of the source, hash of the config.

Written into every ``metrics.json`` under ``"provenance"`` so a number can be traced to the code
and the exact configuration that produced it.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import subprocess
from pathlib import Path
from typing import Any

from dancempc import __version__

__all__ = ["config_sha256", "git_state", "provenance"]

log = logging.getLogger(__name__)


def config_sha256(config_yaml: str) -> str:
    """SHA-256 (hex) of the ``config.yaml`` text as written beside the results."""
    return hashlib.sha256(config_yaml.encode()).hexdigest()


@functools.cache
def git_state() -> tuple[str | None, bool | None]:
    """``(commit SHA, dirty)`` of the git checkout the package is imported from.

    ``(None, None)`` when the package is not in a git work tree (a regular install) or git is
    missing; the working directory plays no part.
    """
    source = Path(__file__).resolve().parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(source), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        top = subprocess.run(
            ["git", "-C", str(source), "rev-parse", "--show-toplevel"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        if not (source.is_relative_to(Path(top).resolve())):
            return None, None
        status = subprocess.run(
            ["git", "-C", str(source), "status", "--porcelain", "--untracked-files=no", "."],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError) as error:
        log.debug("no git provenance: %s", error)
        return None, None
    return sha or None, bool(status.strip())


def provenance(config_yaml: str) -> dict[str, Any]:
    """The provenance record of one result: version, git SHA and dirty flag, config hash."""
    sha, dirty = git_state()
    return {
        "dancempc_version": __version__,
        "git_sha": sha,
        "git_dirty": dirty,
        "config_sha256": config_sha256(config_yaml),
    }
