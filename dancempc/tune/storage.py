"""Where a study lives: the ``--storage`` location, opening it, and creating the study once.

Two kinds of storage, both Optuna's own:

- a **journal file** (:class:`optuna.storages.JournalStorage` on a
  :class:`~optuna.storages.journal.JournalFileBackend`): the default, ``<out>/study.journal``.
  Optuna recommends it over SQLite for several processes on one machine (its FAQ on SQLite
  concurrency, written for optuna#4002): every change is appended to one log under a file lock,
  so popping the enqueued trial and creating the study are atomic.
- an **SQLAlchemy URL** (:class:`optuna.storages.RDBStorage`): PostgreSQL or MySQL for several
  machines, or SQLite for one process. Heartbeats fail the trials of a process that died and
  :class:`~optuna.storages.RetryHeartbeatStaleTrialCallback` re-enqueues their parameters. Table
  creation is serialised by a PostgreSQL advisory lock (a MySQL named lock), which Optuna leaves
  to its users (optuna#1092, #4621). SQLite is not safe for several processes (Optuna's FAQ:
  Python's sqlite3 reads outside the transaction that writes, so two processes can pop the same
  WAITING trial); :func:`open_storage` warns when it is asked to.

The study is created by whichever process comes first (the storage's unique study name decides);
that process alone enqueues the base trial and then marks the study ready (its ``fingerprint``
user attribute). Every other process waits for the mark. So the base trial is enqueued exactly once
however many processes start together (``enqueue_trial(skip_if_exists=True)`` alone is not atomic).

Passwords never leave this module in clear: :class:`StorageLocation` parses a URL with
SQLAlchemy's :func:`~sqlalchemy.engine.make_url` and renders it with the password and every
secret query parameter replaced by ``***``; :meth:`StorageLocation.redact` scrubs them from any
text (an error message of a driver, say).
"""

from __future__ import annotations

import contextlib
import logging
import re
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal
from urllib.parse import quote, quote_plus

from dancempc.errors import DanceMpcError

if TYPE_CHECKING:
    import optuna
    from sqlalchemy.engine import URL

    from dancempc.tune.problem import TuneProblem

__all__ = [
    "COUNTED_STATES",
    "GRACE_PERIOD_S",
    "HEARTBEAT_INTERVAL_S",
    "MAX_RETRY",
    "StorageLocation",
    "TuneStorageError",
    "close_storage",
    "count_trials",
    "default_storage",
    "open_storage",
    "open_study",
    "parse_storage",
    "retry_callback",
]

log = logging.getLogger(__name__)

HEARTBEAT_INTERVAL_S = 5
"""How often a running trial records a heartbeat in an RDB storage [s]."""
GRACE_PERIOD_S = 60
"""A RUNNING trial without a heartbeat for this long is failed and retried [s]."""
MAX_RETRY = 2
"""How often the parameters of a killed trial are re-enqueued."""
READY_TIMEOUT_S = 60.0
"""How long a process waits for the creator of a new study to mark it ready [s]."""
COUNTED_STATES = ("COMPLETE", "PRUNED")
"""Trial states that count towards the study's total."""

SECRET_QUERY_KEY = re.compile(r"pass|pwd|secret|token|credential|api_?key", re.IGNORECASE)
"""Query parameters of a URL whose value is hidden (``?password=``, ``?sslpassword=``, ...)."""

_LOCK_KEY = 0x64616E63  # "danc": the advisory lock that serialises Optuna's table creation


class TuneStorageError(DanceMpcError, RuntimeError):
    """The study storage cannot be opened or holds an incompatible study."""


@dataclass(frozen=True)
class StorageLocation:
    """A parsed ``--storage``: a journal file or an SQLAlchemy URL, and the secrets it holds.

    ``str()`` is the safe rendering (password and secret query values as ``***``).
    """

    kind: Literal["journal", "rdb"]
    path: Path | None = None
    url: URL | None = None
    secrets: tuple[str, ...] = field(default=(), repr=False)

    def __str__(self) -> str:
        if self.kind == "journal":
            return str(self.path)
        assert self.url is not None
        hidden = {k: "***" for k in self.url.query if SECRET_QUERY_KEY.search(k)}
        shown = self.url.update_query_dict(hidden).render_as_string(hide_password=True)
        return shown.replace("%2A%2A%2A", "***")

    def __repr__(self) -> str:
        return f"StorageLocation({str(self)!r})"

    @property
    def dialect(self) -> str:
        """``journal``, ``sqlite``, ``postgresql``, ``mysql``, ..."""
        if self.url is None:
            return "journal"
        return str(self.url.get_backend_name())

    def redact(self, text: str) -> str:
        """``text`` with every secret of this location replaced by ``***``."""
        for secret in sorted(self.secrets, key=len, reverse=True):
            for form in {secret, quote(secret, safe=""), quote_plus(secret)}:
                text = text.replace(form, "***")
        return text

    def engine_url(self) -> str:
        """The URL with its password, for the driver only (never log or print this)."""
        assert self.url is not None
        return self.url.render_as_string(hide_password=False)


def default_storage(out_dir: Path) -> str:
    """The journal file ``<out_dir>/study.journal``."""
    return str((out_dir / "study.journal").resolve())


def _redact_unparsed(text: str) -> str:
    """Hide what could be a password in a string SQLAlchemy could not parse."""
    scheme, sep, rest = text.partition("://")
    if sep and "@" in rest:
        text = f"{scheme}://***@{rest.rpartition('@')[2]}"
    return re.sub(r"([?&][^=&]*(?:pass|pwd|secret|token)[^=&]*=)[^&]*", r"\1***", text, flags=re.I)


def parse_storage(text: str) -> StorageLocation:
    """Parse ``--storage``: a path (journal file) or an SQLAlchemy URL (``dialect[+driver]://``).

    With two or more ``@``, the user information ends at the last one (so a password may hold an
    unencoded ``@``; an ``@`` after the host must then be percent-encoded, ``%40``).

    Raises
    ------
    TuneStorageError
        If it is neither, naming it with its secrets hidden.
    """
    if "://" not in text:
        path = Path(text).expanduser()
        if path.is_dir():
            raise TuneStorageError(
                f"--storage {text}: is a directory; give a journal file (e.g. {path}/study.journal)"
                " or an SQLAlchemy URL (postgresql://user:password@host/db)"
            )
        return StorageLocation("journal", path=path.resolve())
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    shown = _redact_unparsed(text)
    if text.partition("://")[2].count("@") >= 2:  # an unencoded '@' in the password
        url = _reparse_at_last_at(text, shown)
    else:
        try:
            url = make_url(text)
        except (ArgumentError, ValueError) as error:
            reason = _redact_unparsed(str(error).replace(text, shown))
            raise TuneStorageError(
                f"--storage {shown}: not an SQLAlchemy URL ({reason}); allowed: "
                "dialect[+driver]://user:password@host[:port]/database or a journal file path"
            ) from None
    secrets = [str(url.password)] if url.password else []
    for key, value in url.query.items():
        if SECRET_QUERY_KEY.search(key):
            secrets += [value] if isinstance(value, str) else list(value)
    return StorageLocation("rdb", url=_with_driver(url), secrets=tuple(s for s in secrets if s))


def _reparse_at_last_at(text: str, shown: str) -> URL:
    """Parse ``text`` with the user information ending at its last ``@`` (percent-encoded)."""
    from urllib.parse import unquote

    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    scheme, _, rest = text.partition("://")
    userinfo, _, tail = rest.rpartition("@")
    user, sep, password = userinfo.partition(":")
    encoded = quote(unquote(user), safe="")
    if sep:
        encoded += ":" + quote(unquote(password), safe="")
    try:
        url = make_url(f"{scheme}://{encoded}@{tail}")
    except (ArgumentError, ValueError):
        url = None
    if url is None or url.host is None or "@" in url.host:
        raise TuneStorageError(
            f"--storage {shown}: cannot tell the password from the host; percent-encode it "
            "(@ as %40, / as %2F, ? as %3F)"
        )
    return url


def _with_driver(url: URL) -> URL:
    """``postgresql://`` means psycopg 3 to SQLAlchemy 2.1; use psycopg2 when only it exists."""
    if url.drivername not in ("postgresql", "postgres"):
        return url
    import importlib.util

    if importlib.util.find_spec("psycopg") is None and importlib.util.find_spec("psycopg2"):
        return url.set(drivername="postgresql+psycopg2")
    return url.set(drivername="postgresql")


# ------------------------------------------------------------------------------- opening


@contextlib.contextmanager
def _schema_lock(location: StorageLocation) -> Iterator[None]:
    """Serialise Optuna's table creation across processes (optuna#1092, #4621)."""
    if location.dialect not in ("postgresql", "mysql"):
        yield
        return
    import sqlalchemy

    engine = sqlalchemy.create_engine(location.engine_url(), poolclass=sqlalchemy.pool.NullPool)
    try:
        with engine.connect() as connection:
            if location.dialect == "postgresql":
                lock = f"SELECT pg_advisory_lock({_LOCK_KEY})"
                unlock = f"SELECT pg_advisory_unlock({_LOCK_KEY})"
            else:
                lock = f"SELECT GET_LOCK('dancempc_optuna_{_LOCK_KEY}', 120)"
                unlock = f"SELECT RELEASE_LOCK('dancempc_optuna_{_LOCK_KEY}')"
            connection.exec_driver_sql(lock)
            try:
                yield
            finally:
                connection.exec_driver_sql(unlock)
    finally:
        engine.dispose()


def retry_callback() -> optuna.storages.RetryHeartbeatStaleTrialCallback:
    """Optuna's callback that re-enqueues a dead trial's parameters as a WAITING trial."""
    import optuna

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        return optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)


def open_storage(
    location: StorageLocation | str, processes: int = 1, create: bool = True
) -> optuna.storages.BaseStorage:
    """Open (creating if needed) the storage; close it with :func:`close_storage`.

    ``processes`` is how many will use it (SQLite warns above 1); ``create=False`` skips Optuna's
    table creation and schema check, for a storage this job already opened once.

    Raises
    ------
    TuneStorageError
        If it cannot be opened; the message names the location with its secrets hidden.
    """
    import optuna

    if isinstance(location, str):
        location = parse_storage(location)
    if location.dialect == "sqlite" and processes > 1:
        log.warning(
            "SQLite is not safe for %d processes (Optuna's FAQ); use the default journal file "
            "or PostgreSQL",
            processes,
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            if location.kind == "journal":
                assert location.path is not None
                location.path.parent.mkdir(parents=True, exist_ok=True)
                from optuna.storages.journal import JournalFileBackend

                return optuna.storages.JournalStorage(JournalFileBackend(str(location.path)))
            assert location.url is not None
            if location.dialect == "sqlite":  # wait for the file lock instead of failing
                engine_kwargs: dict[str, Any] = {"connect_args": {"timeout": 120}}
            else:
                engine_kwargs = {"pool_pre_ping": True}
            with _schema_lock(location) if create else contextlib.nullcontext():
                return optuna.storages.RDBStorage(
                    location.engine_url(),
                    engine_kwargs=engine_kwargs,
                    skip_compatibility_check=not create,
                    heartbeat_interval=HEARTBEAT_INTERVAL_S,
                    grace_period=GRACE_PERIOD_S,
                    heartbeat_stale_trial_callback=retry_callback(),
                    skip_table_creation=not create,
                )
    except TuneStorageError:
        raise
    except Exception as error:  # sqlalchemy and the drivers raise many kinds
        reason = location.redact(f"{type(error).__name__}: {error}")
        raise TuneStorageError(f"cannot open the study storage {location}: {reason}") from None


def close_storage(storage: optuna.storages.BaseStorage) -> None:
    """Release the storage's connections (RDB); nothing to do for a journal."""
    engine = getattr(storage, "engine", None)
    if engine is not None:
        engine.dispose()


# ------------------------------------------------------------------------------- the study


def count_trials(study: optuna.Study) -> dict[str, int]:
    """Number of trials per state name, plus ``counted`` (COMPLETE + PRUNED)."""
    counts: dict[str, int] = {}
    for trial in study.get_trials(deepcopy=False):
        counts[trial.state.name] = counts.get(trial.state.name, 0) + 1
    counts["counted"] = sum(counts.get(s, 0) for s in COUNTED_STATES)
    return counts


def open_study(
    problem: TuneProblem,
    storage: optuna.storages.BaseStorage,
    sampler: optuna.samplers.BaseSampler | None = None,
    clock: Any = time,
) -> tuple[optuna.Study, bool]:
    """Create the study, or load it once its creator marked it ready; True if this call created it.

    The creator enqueues the base trial (once) before marking the study ready.

    Raises
    ------
    TuneStorageError
        If the study was created from a different spec, has other directions, or its creator
        never marked it ready.
    """
    import optuna
    from optuna.study import StudyDirection

    spec = problem.spec
    directions = [StudyDirection[d.upper()] for d in spec.objective.directions]
    created = False
    try:
        storage.create_new_study(directions, spec.name)
        created = True
    except optuna.exceptions.DuplicatedStudyError:
        pass
    study = optuna.load_study(study_name=spec.name, storage=storage, sampler=sampler)
    fingerprint = problem.fingerprint()
    if created:
        if spec.include_base:
            _enqueue_base(study, problem)
        study.set_user_attr("objective_names", spec.objective.names)
        study.set_user_attr("fingerprint", fingerprint)  # last: the study is ready
        log.info("created study %s", spec.name)
        return study, True
    deadline = clock.monotonic() + READY_TIMEOUT_S
    while (existing := study.user_attrs.get("fingerprint")) is None:
        if clock.monotonic() > deadline:
            raise TuneStorageError(
                f"study {spec.name!r} exists but its creator never finished setting it up "
                f"(waited {READY_TIMEOUT_S:g} s); delete it (optuna delete-study) or rename it"
            )
        clock.sleep(0.2)
    if existing != fingerprint:
        raise TuneStorageError(
            f"study {spec.name!r} in this storage was created from a different spec "
            "(experiments, search space, objective or constraints changed); "
            "use another --out or --storage, or rename the study ('name:')"
        )
    if [d.name.lower() for d in study.directions] != spec.objective.directions:
        raise TuneStorageError(f"study {spec.name!r} has other objective directions")
    return study, False


def _enqueue_base(study: optuna.Study, problem: TuneProblem) -> None:
    distributions = problem.distributions
    for key, value in problem.base_params.items():
        dist = distributions[key]
        try:
            contained = dist._contains(dist.to_internal_repr(value))
        except Exception:
            contained = False
        if not contained:
            log.info("base value %s = %r is outside the search space: not enqueued", key, value)
            return
    study.enqueue_trial(problem.base_params, user_attrs={"base": True}, skip_if_exists=True)
