"""Generated blocks in a Markdown file: the text between two marker lines, rewritten in place.

The README's configuration reference (:func:`dancempc.config.update_readme`) and metric table
(:func:`dancempc.metrics.update_readme`) are generated this way. The file is written to a
temporary file beside it and renamed over it, so it is never left half-written.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["replace_block"]


def replace_block(path: str | Path, start: str, end: str, body: str) -> bool:
    """Put ``body`` between the lines ``start`` and ``end`` of ``path``; True if it changed.

    Raises
    ------
    ValueError
        If ``path`` does not hold ``start`` followed by ``end`` (the file is left as it was).
    """
    path = Path(path)
    text = path.read_text()
    head, found, rest = text.partition(start)
    _, found_end, tail = rest.partition(end)
    if not (found and found_end):
        raise ValueError(f"{path} has no block between {start!r} and {end!r}")
    new = f"{head}{start}\n{body}\n{end}{tail}"
    if new == text:
        return False
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as out:
            out.write(new)
        os.chmod(tmp, path.stat().st_mode & 0o7777)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return True
