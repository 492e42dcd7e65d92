"""Writing a run directory atomically (DESIGN section 6).

Everything is written into a hidden temporary folder beside the destination and renamed into place
once complete, so an interrupted run leaves either a complete directory or none. A directory is
complete when it holds ``config.yaml``, ``timeseries.csv``, ``metrics.json``, ``log.mcap`` and the
figures it was asked for (``dancempc run`` draws them; ``dancempc compare`` by default only its
overlays, see ``--figures``); the last file written inside the temporary folder is ``.complete``.

Output safety (issue 15), shared by every command: an output path is checked before any work
(:func:`check_output_dir`, :func:`check_output_file`, :func:`claim_output_dir`), nothing a user
made is overwritten, and the commands' own temporaries are named
``.<name>.tmp-dancempc-<pid>-<random>`` so that one left by a killed process is recognised and
removed at the next start (:func:`clean_stale_temporaries`), and never anything else.
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Callable, Iterator, Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dancempc.errors import OutputError

__all__ = [
    "atomic_directory",
    "check_output_dir",
    "check_output_file",
    "claim_output_dir",
    "clean_stale_temporaries",
    "default_run_dir",
    "is_compare_dir",
    "is_run_dir",
    "read_run",
    "read_timeseries",
    "respect_umask",
    "summary",
    "temporary_path",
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


_TMP_TAG = ".tmp-dancempc-"
_TMP_RE = re.compile(r"^\..+\.tmp-dancempc-(\d+)-[A-Za-z0-9_]+$")
OWNER_MARKER = ".dancempc"
"""File a command writes into an output directory it made (holds the command's name)."""


def _tmp_prefix(final: Path) -> str:
    return f".{final.name}{_TMP_TAG}{os.getpid()}-"


def temporary_path(final: str | Path) -> Path:
    """A hidden, recognisably named temporary path beside ``final`` (rename it into place)."""
    final = Path(final)
    return final.with_name(_tmp_prefix(final) + secrets.token_hex(4))


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def clean_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporaries of dancempc processes that no longer run from ``folder``.

    Only entries named as :func:`temporary_path` and :func:`atomic_directory` name them, whose
    process id is not alive, are removed (a symbolic link is unlinked, never followed).
    Returns what was removed.
    """
    folder = Path(folder)
    removed: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = _TMP_RE.match(entry.name)
        if match is None or _alive(int(match.group(1))):
            continue
        try:
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
        except OSError as error:
            log.warning("could not remove the stale temporary %s: %s", entry, error)
            continue
        log.info("removed the stale temporary %s (its process is gone)", entry)
        removed.append(entry)
    return removed


def _check_writable(path: Path) -> None:
    """Raise OutputError unless a file can be created in ``path``'s folder (made if missing)."""
    folder = path.parent
    ancestor = folder
    while not ancestor.exists():
        if ancestor.is_symlink():
            raise OutputError(str(path), f"{ancestor} is a broken symbolic link")
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise OutputError(str(path), f"{ancestor} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=_tmp_prefix(path), dir=ancestor)
    except OSError as error:
        raise OutputError(
            str(path), f"cannot write in {ancestor} ({error.strerror or error})"
        ) from None
    os.close(fd)
    os.unlink(probe)


def check_output_dir(path: str | Path) -> Path:
    """Check, before any work, that ``path`` can become a new output directory.

    It must not be a symbolic link, a file or a non-empty directory, and its folder must be
    writable. Stale temporaries of dancempc beside it are removed.

    Raises
    ------
    OutputError
        Saying what is wrong and what is allowed.
    """
    path = Path(path)
    if path.is_symlink():
        raise OutputError(str(path), "is a symbolic link; give a real, new directory")
    if path.exists():
        if not path.is_dir():
            raise OutputError(str(path), "exists and is not a directory; give a new directory")
        if any(path.iterdir()):
            raise OutputError(
                str(path),
                "exists and is not empty (nothing is overwritten); give a new or empty directory",
            )
    _check_writable(path)
    clean_stale_temporaries(_existing(path.parent))
    return path


def check_output_file(
    path: str | Path, inputs: tuple[str | Path | None, ...] = (), force: bool = False
) -> Path:
    """Check, before any work, that the file ``path`` may be written.

    Never an input of the command (even with ``force``), a symbolic link or a directory; an
    existing file only with ``force``; its folder must be writable. Stale temporaries of
    dancempc beside it are removed.

    Raises
    ------
    OutputError
        Saying what is wrong and what is allowed.
    """
    path = Path(path)
    for source in inputs:
        if source is not None and _same_file(path, Path(source)):
            raise OutputError(str(path), f"is the input {source}; give another output path")
    if path.is_symlink():
        raise OutputError(str(path), "is a symbolic link; give a real file path")
    if path.is_dir():
        raise OutputError(str(path), "is a directory; give a file path")
    if path.exists() and not force:
        raise OutputError(
            str(path),
            "exists and dancempc does not overwrite a file it was not asked to "
            "(pass --force, or give another path)",
        )
    _check_writable(path)
    clean_stale_temporaries(_existing(path.parent))
    return path


def claim_output_dir(path: str | Path, owner: str) -> Path:
    """Create (or re-open) an output directory that ``owner`` (a command name) may fill.

    A new or empty directory is claimed by writing :data:`OWNER_MARKER` with ``owner`` in it; a
    directory holding that marker was made by the same command and is re-opened (a resumed
    study); any other existing directory, a file or a symbolic link is refused.

    Raises
    ------
    OutputError
        Saying what is wrong and what is allowed.
    """
    path = Path(path)
    if path.is_symlink():
        raise OutputError(str(path), "is a symbolic link; give a real directory")
    marker = path / OWNER_MARKER
    if path.exists():
        if not path.is_dir():
            raise OutputError(str(path), "exists and is not a directory")
        if marker.is_file() and not marker.is_symlink():
            if marker.read_text().strip() == owner:
                clean_stale_temporaries(path)
                return path
        if any(path.iterdir()):
            raise OutputError(
                str(path),
                f"exists and holds files that 'dancempc {owner}' did not write (nothing is "
                "overwritten); give a new or empty directory",
            )
    _check_writable(marker)
    path.mkdir(parents=True, exist_ok=True)
    marker.write_text(owner + "\n")
    return path


def _existing(folder: Path) -> Path:
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


@contextlib.contextmanager
def atomic_directory(final: str | Path) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``final`` when the block completes without error.

    Raises
    ------
    OutputError
        If ``final`` exists and is not empty (nothing is overwritten), is a file or a symbolic
        link, or its folder is not writable (see :func:`check_output_dir`).
    """
    final = Path(final)
    check_output_dir(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    # The name first, the folder inside the ``try``: a signal (Ctrl-C, SIGTERM) that arrives
    # just after the folder is made is then cleaned up too (mkdtemp returning it is not atomic).
    tmp = temporary_path(final)
    try:
        tmp.mkdir(mode=0o700)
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


def summary(run: Any, metrics: dict[str, Any], config_text: str | None = None) -> dict[str, Any]:
    """What ``metrics.json`` holds: the metrics, the run's outcome and its provenance.

    ``config_text`` is ``dump(run.config)`` if the caller has it already (it is not cheap).
    """
    from dancempc.config import dump
    from dancempc.outcome import judge
    from dancempc.provenance import provenance

    return {
        **metrics,
        "outcome": judge(run.data, run.config.dt_s).as_dict(),
        "provenance": provenance(dump(run.config) if config_text is None else config_text),
    }


def write_run(
    run: Any,
    metrics: dict[str, Any],
    out_dir: str | Path,
    figures: Callable[[Any], Mapping[str, Any]] | None = None,
    run_summary: dict[str, Any] | None = None,
    config_text: str | None = None,
) -> Path:
    """Write config.yaml, timeseries.csv, metrics.json, log.mcap and figures into ``out_dir``.

    Atomically; ``log.mcap`` is the ROS 2 log (:mod:`dancempc.runtime.mcaplog`).

    ``figures(run)`` returns matplotlib figures by file name (:func:`dancempc.plots.run_figures`).
    ``run_summary`` is :func:`summary` of ``(run, metrics)`` and ``config_text`` is
    ``dump(run.config)`` if the caller has them already.
    """
    from dancempc.config import dump
    from dancempc.runtime.mcaplog import write_run_mcap

    with atomic_directory(out_dir) as tmp:
        if config_text is None:
            config_text = dump(run.config)
        (tmp / "config.yaml").write_text(config_text)
        write_timeseries(tmp / "timeseries.csv", run.data)
        if run_summary is None:
            run_summary = summary(run, metrics, config_text)
        write_json(tmp / "metrics.json", run_summary)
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
