"""Writing a run directory atomically (DESIGN section 6).

Everything is written into a hidden temporary folder beside the destination and renamed into place
once complete, so an interrupted run leaves either a complete directory or none. A directory is
complete when it holds ``config.yaml``, ``timeseries.csv``, ``metrics.json``, ``log.mcap`` and its
figures; the
last file written inside the temporary folder is ``.complete``.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dancempc.config import dump

__all__ = [
    "atomic_directory",
    "default_run_dir",
    "respect_umask",
    "write_run",
    "write_timeseries",
]

log = logging.getLogger(__name__)


def default_run_dir(name: str, mode: str, root: str | Path = "runs") -> Path:
    """``runs/<experiment>-<mode>-<timestamp>``."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S%fZ")
    return Path(root) / f"{name}-{mode}-{stamp}"


def _umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def respect_umask(path: str | Path) -> None:
    """Give a file or folder made by :mod:`tempfile` (0600/0700) the user's umask permissions.

    Outputs are renamed into place from temporary names, so they would otherwise stay private
    whatever the umask says.
    """
    path = Path(path)
    base = 0o777 if path.is_dir() else 0o666
    os.chmod(path, base & ~_umask())


@contextlib.contextmanager
def atomic_directory(final: str | Path) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``final`` when the block completes without error.

    Raises
    ------
    FileExistsError
        If ``final`` exists and is not empty (nothing is overwritten).
    """
    final = Path(final)
    if final.exists() and any(final.iterdir()):
        raise FileExistsError(f"output directory {final} exists and is not empty")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        respect_umask(tmp)
        yield tmp
        (tmp / ".complete").write_text("ok\n")
        if final.exists():
            final.rmdir()
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_timeseries(path: Path, data: dict[str, np.ndarray]) -> None:
    """One row per control tick; the header names each column with its unit suffix."""
    names = list(data)
    columns = [data[n] for n in names]
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(names)
        for row in zip(*columns, strict=True):
            writer.writerow([v if isinstance(v, str) else f"{float(v):.9g}" for v in row])


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def write_json(path: Path, payload: dict[str, Any]) -> None:
    """Write JSON with non-finite numbers as null."""
    path.write_text(json.dumps(_json_safe(payload), indent=2, sort_keys=False) + "\n")


def write_run(
    run: Any,
    metrics: dict[str, Any],
    out_dir: str | Path,
    figures: Callable[[Any, Path], list[Path]] | None = None,
) -> Path:
    """Write config.yaml, timeseries.csv, metrics.json, log.mcap and figures into ``out_dir``.

    Atomically; ``log.mcap`` is the ROS 2 log (:mod:`dancempc.runtime.mcaplog`).
    """
    from dancempc.provenance import provenance
    from dancempc.runtime.mcaplog import write_run_mcap

    config_yaml = dump(run.config)
    with atomic_directory(out_dir) as tmp:
        (tmp / "config.yaml").write_text(config_yaml)
        write_timeseries(tmp / "timeseries.csv", run.data)
        write_json(tmp / "metrics.json", {**metrics, "provenance": provenance(config_yaml)})
        write_run_mcap(
            tmp / "log.mcap",
            run.data,
            {"experiment": run.config.name, "mode": run.config.corrector.mode},
        )
        if figures is not None:
            figures(run, tmp)
    log.info("wrote run directory %s", out_dir)
    return Path(out_dir)
