"""What every benchmark's ``--json-out FILE`` does: the JSON via a temporary file, renamed."""

from __future__ import annotations

import json
import os
from typing import Any


def write_json(path: str, payload: Any) -> None:
    """``payload`` as indented JSON at ``path``; a reader never sees a half-written file."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as handle:
        json.dump(payload, handle, indent=2)
    os.replace(tmp, path)
