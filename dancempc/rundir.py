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
from collections.abc import Callable, Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dancempc.config import dump

__all__ = [
    "atomic_directory",
    "default_run_dir",
    "is_compare_dir",
    "is_run_dir",
    "read_run",
    "read_timeseries",
    "respect_umask",
    "summary",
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


def read_timeseries(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``timeseries.csv`` back: float columns, strings for the named string columns."""
    from dancempc.simulate import STRING_COLUMNS

    with Path(path).open(newline="") as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise ValueError(f"{path} is empty")
    names, body = rows[0], rows[1:]
    columns = list(zip(*body, strict=True)) if body else [()] * len(names)
    return {
        name: np.asarray(col, dtype=object) if name in STRING_COLUMNS else np.asarray(col, float)
        for name, col in zip(names, columns, strict=True)
    }


def is_run_dir(path: str | Path) -> bool:
    """A run directory holds config.yaml, timeseries.csv and metrics.json."""
    path = Path(path)
    return all((path / n).is_file() for n in ("config.yaml", "timeseries.csv", "metrics.json"))


def is_compare_dir(path: str | Path) -> bool:
    """A compare directory holds a run directory per mode and ``comparison/``."""
    path = Path(path)
    return (path / "comparison").is_dir() and any(is_run_dir(p) for p in path.iterdir())


def read_run(path: str | Path) -> Any:
    """Rebuild a :class:`~dancempc.simulate.Run` from a run directory (for figures and replays).

    Raises
    ------
    DanceMpcError
        If ``path`` is not a complete run directory; ConfigError if its config.yaml is invalid.
    """
    from dancempc.config import load
    from dancempc.errors import DanceMpcError
    from dancempc.reference import build_reference
    from dancempc.simulate import Run, corrected_waypoints

    path = Path(path)
    if not is_run_dir(path):
        raise DanceMpcError(
            f"{path} is not a run directory (needs config.yaml, timeseries.csv and metrics.json)"
        )
    config = load(path / "config.yaml")
    try:
        data = read_timeseries(path / "timeseries.csv")
    except (ValueError, KeyError) as error:
        raise DanceMpcError(f"{path / 'timeseries.csv'} is malformed: {error}") from None
    reference = build_reference(config.reference)
    return Run(
        config=config,
        data=data,
        reference=reference,
        waypoints_corrected=corrected_waypoints(reference, data),
        wall_time_s=float("nan"),
    )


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


def summary(run: Any, metrics: dict[str, Any]) -> dict[str, Any]:
    """What ``metrics.json`` holds: the metrics, the run's outcome and its provenance."""
    from dancempc.outcome import judge
    from dancempc.provenance import provenance

    return {
        **metrics,
        "outcome": judge(run.data, run.config.dt_s).as_dict(),
        "provenance": provenance(dump(run.config)),
    }


def write_run(
    run: Any,
    metrics: dict[str, Any],
    out_dir: str | Path,
    figures: Callable[[Any], Mapping[str, Any]] | None = None,
) -> Path:
    """Write config.yaml, timeseries.csv, metrics.json, log.mcap and figures into ``out_dir``.

    Atomically; ``log.mcap`` is the ROS 2 log (:mod:`dancempc.runtime.mcaplog`).

    ``figures(run)`` returns matplotlib figures by file name (:func:`dancempc.plots.run_figures`).
    """
    from dancempc.runtime.mcaplog import write_run_mcap

    with atomic_directory(out_dir) as tmp:
        (tmp / "config.yaml").write_text(dump(run.config))
        write_timeseries(tmp / "timeseries.csv", run.data)
        write_json(tmp / "metrics.json", summary(run, metrics))
        write_run_mcap(
            tmp / "log.mcap",
            run.data,
            {"experiment": run.config.name, "mode": run.config.corrector.mode},
        )
        if figures is not None:
            from dancempc.plots import save_figures

            save_figures(figures(run), tmp)
    log.info("wrote run directory %s", out_dir)
    return Path(out_dir)
