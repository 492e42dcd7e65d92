"""Shared fixtures: experiment loading and cached closed-loop runs."""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import settings

from dancempc import config as cfg
from dancempc.config import ExperimentConfig

REPO = Path(__file__).resolve().parents[1]

# Property tests: `make test` (and CI) draws the same examples every run, so its verdict does not
# depend on luck; `make fuzz` explores new ones (HYPOTHESIS_PROFILE=explore, more examples). A
# counterexample found there is printed with its @reproduce_failure blob: add it as an
# @example to the test. No deadline: a verdict never depends on the machine's speed or load
# (a first example that imports a module took 0.6 s on a loaded machine, over the 0.2 s default).
settings.register_profile("deterministic", derandomize=True, print_blob=True, deadline=None)
settings.register_profile(
    "explore", derandomize=False, max_examples=400, print_blob=True, deadline=None
)
HYPOTHESIS_PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "deterministic")
settings.load_profile(HYPOTHESIS_PROFILE)


def _no_local_constants() -> None:
    """Hypothesis (>= 6.131) also draws, now and then, constants it finds in the source of the
    *local* modules (dancempc, benchmarks: not tests) that are in ``sys.modules`` at the time of
    the draw. Which of them are imported depends on which tests ran before (a subset of files,
    a lazy import inside a test), so the same derandomized test drew different examples alone
    and in the full suite (issue 19: a braking-reserve property failed only in
    ``pytest tests/test_figure_phase.py tests/test_following.py``). The deterministic profile
    therefore draws no local constants: every test draws the same examples whatever ran before
    (tests/test_hypothesis_profile.py). Hypothesis has no setting for it; the hook is
    internal, so a release that renames it fails here, loudly, instead of silently drifting.
    """
    from hypothesis.internal.conjecture import providers
    from hypothesis.internal.constants_ast import Constants

    if not callable(getattr(providers, "_get_local_constants", None)):
        raise RuntimeError(
            "hypothesis.internal.conjecture.providers._get_local_constants is gone: the "
            "deterministic profile cannot switch off local constants (tests/conftest.py)"
        )
    empty = Constants()
    providers._get_local_constants = lambda: empty


if HYPOTHESIS_PROFILE == "deterministic":
    _no_local_constants()
EXPERIMENTS = REPO / "experiments"
SHARED_DATA_ENV = "DANCEMPC_SHARED_DATA"
"""Environment variable naming the shared data folder (the one holding ``imu/broad``)."""


def shared_data_candidates() -> list[Path]:
    """Where the shared data may be: ``$DANCEMPC_SHARED_DATA``, else ``shared/data`` beside the
    repository (or beside the main checkout of a git worktree)."""
    candidates = []
    if os.environ.get(SHARED_DATA_ENV):
        candidates.append(Path(os.environ[SHARED_DATA_ENV]))
    candidates += [REPO.parent / "shared" / "data", REPO / "shared" / "data"]
    git = REPO / ".git"
    if git.is_file():  # a worktree: .git names the main repository's git folder
        text = git.read_text().strip().removeprefix("gitdir:").strip()
        main = Path(text).resolve().parents[2]
        candidates.append(main.parent / "shared" / "data")
    return candidates


def shared_data(relative: str, marker: str) -> Path | None:
    """The shared data folder ``relative`` (e.g. ``imu/broad``) holding ``marker``, or None."""
    for base in shared_data_candidates():
        if (base / relative / marker).is_file():
            return base / relative
    return None


def missing_shared_data(relative: str) -> str:
    """The skip message when shared data is truly absent: where it was looked for."""
    where = ", ".join(str(c / relative) for c in shared_data_candidates())
    return f"shared data {relative} not found (looked in {where}; set {SHARED_DATA_ENV})"


def experiment(name: str, **updates: Any) -> ExperimentConfig:
    """Load ``experiments/<name>.yaml`` with dotted-key updates applied."""
    config = cfg.load(EXPERIMENTS / f"{name}.yaml")
    return config.with_updates(updates) if updates else config


@cache
def cached_run(name: str, items: tuple[tuple[str, Any], ...] = ()) -> Any:
    """Run an experiment once per session for each distinct set of updates."""
    from dancempc import simulate

    return simulate.run(experiment(name, **dict(items)))


def assert_same_log(a: Any, b: Any, tol: float = 1e-12) -> None:
    """Two runs' logs (:class:`dancempc.simulate.Run`) agree: the same columns, every float column
    within ``tol`` (relative and absolute), every other column equal."""
    for key, col in a.data.items():
        other = b.data[key]
        if col.dtype.kind in "fc":
            np.testing.assert_allclose(other, col, rtol=tol, atol=tol, err_msg=key)
        else:
            assert list(col) == list(other), key
    assert a.data.keys() == b.data.keys()


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture(autouse=True, scope="session")
def _solves_take_no_time() -> Iterator[None]:
    """Every MPC built in a test times its solves on a fake clock on which a solve takes 0 s.

    Session scope, so that it is in force before any fixture of a wider scope runs a simulation.

    So no test depends on the machine's speed or load (``solver.time_budget_s`` is never hit by
    accident); a test about late solves passes its own :class:`~dancempc.clock.StepClock` or a
    deterministic fault (``corrector.fault``, ``force_failure``).
    """
    from dancempc import clock

    with clock.using_clock(lambda: clock.StepClock(0.0)):
        yield


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="session")
def postgres_url():
    """DANCEMPC_TEST_POSTGRES_URL (set by .ci/run), else a throwaway local server if installed."""
    try:
        import psycopg2  # noqa: F401
    except ImportError:
        pytest.skip("PostgreSQL test skipped: psycopg2 is not installed (pip install -e .[test])")
    url = os.environ.get("DANCEMPC_TEST_POSTGRES_URL")
    if url:
        yield url
        return
    initdb = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb")) or [shutil.which("initdb")]
    if not initdb[-1]:
        pytest.skip(
            "PostgreSQL test skipped: DANCEMPC_TEST_POSTGRES_URL is not set and no PostgreSQL "
            "server is installed (.ci/run installs one; or apt-get install postgresql)"
        )
    bindir = Path(initdb[-1]).parent
    folder = Path(tempfile.mkdtemp(prefix="dancempc-pg-test-"))
    runas: list[str] = []
    if os.geteuid() == 0:  # the server refuses to run as root
        shutil.chown(folder, "postgres")
        runas = ["runuser", "-u", "postgres", "--"]
    port = _free_port()
    data = folder / "data"
    try:
        subprocess.run(
            [*runas, str(bindir / "initdb"), "-D", str(data), "-U", "dancempc", "--auth=trust"],
            check=True,
            capture_output=True,
        )
        options = f"-c listen_addresses=127.0.0.1 -p {port} -k {folder}"
        subprocess.run(
            [*runas, str(bindir / "pg_ctl"), "-D", str(data), "-l", str(folder / "log"), "-w"]
            + ["-o", options, "start"],
            check=True,
            capture_output=True,
        )
    except (subprocess.CalledProcessError, OSError) as error:
        shutil.rmtree(folder, ignore_errors=True)
        pytest.skip(f"PostgreSQL test skipped: could not start a local server: {error}")
    try:
        subprocess.run(
            [str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "dancempc"]
            + ["dancempc_test"],
            check=True,
            capture_output=True,
        )
        yield f"postgresql://dancempc@127.0.0.1:{port}/dancempc_test"
    finally:
        subprocess.run(
            [*runas, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"],
            capture_output=True,
        )
        shutil.rmtree(folder, ignore_errors=True)
