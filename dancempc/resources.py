"""Files shipped inside the package (the robot model), found with :mod:`importlib.resources`.

A regular install (``pip install .``) puts ``dancempc/models/`` beside the code, so the default
plant works outside a clone; in a clone, ``models/`` at the top is a link to the same folder.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib.resources
from pathlib import Path

__all__ = ["package_file"]

_EXTRACTED = contextlib.ExitStack()
atexit.register(_EXTRACTED.close)


def package_file(relative: str | Path) -> Path | None:
    """The file ``relative`` (e.g. ``models/dancer.urdf``) inside the package, or None.

    Returns a filesystem path (extracted to a temporary file if the package is zipped, kept until
    the interpreter exits), since Pinocchio reads URDFs by path.
    """
    resource = importlib.resources.files("dancempc").joinpath(*Path(relative).parts)
    if not resource.is_file():
        return None
    if isinstance(resource, Path):
        return resource
    return Path(_EXTRACTED.enter_context(importlib.resources.as_file(resource)))
