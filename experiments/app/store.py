"""The MLflow store: where it is, that it answers, the lock and signal rules of every call to it, and the queries of
its runs.

Store resolution (`resolve_tracking_uri`): an explicit ``uri`` (``tracking.uri=...``), else the environment
variable ``MLFLOW_TRACKING_URI``, else an embedded sqlite store ``mlflow.db`` in the project directory. A tracking
server (``http://host:5000``) or a database URI works the same way. The artifacts go where the store is
(`artifact_root`): ``mlartifacts/`` beside an sqlite database unless ``paths.artifacts`` names a folder, the
server's own artifact store for a server.

The store is checked and created once, before any run (`open_store`): a missing or unwritable directory, a file
that is not an sqlite database or a server that does not answer (within seconds, not MLflow's minutes of retries)
raise `StoreError`, one line naming the URI or the file. MLflow creates and migrates a fresh sqlite database on
the first client that opens it, and two first clients at once corrupt it, so every client of an sqlite store is
opened under a file lock beside the database (`store_lock`, ``<db>.lock``). SIGINT and SIGTERM are held during
every call to a database store (they are delivered when it returns, `uninterrupted`): a migration is never cut
halfway, and an interrupted SQLAlchemy session cannot leave the database locked for the writes that end the runs
KILLED.

The queries: a sweep's children by name (`child_runs`), ending those a killed job left RUNNING (`end_children`),
an earlier run by its tags (`find_run`), every run of an experiment (`iter_runs`), and artifacts.
"""

from __future__ import annotations

import functools
import os
import re
import signal
import tempfile
import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import Any, TypeVar

from filelock import FileLock
from mlflow.entities import Run
from mlflow.tracking import MlflowClient
from sqlalchemy.engine import make_url

T = TypeVar("T")
_HTTP_CHECK = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "5"}


def resolve_tracking_uri(uri: str | None, default_db: str | Path) -> str:
    """The store to use: explicit ``uri``, else $MLFLOW_TRACKING_URI, else ``sqlite:///<default_db>``."""
    if uri:
        return str(uri)
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    return f"sqlite:///{Path(default_db).resolve()}"


def artifact_root(uri: str, artifacts: str | Path | None) -> Path | None:
    """Where an experiment created in the store at ``uri`` keeps its artifacts: ``artifacts`` (``paths.artifacts``)
    if given, else ``mlartifacts/`` beside an sqlite database (the default store's: ``<root>/mlartifacts``); None
    for a server or another database, which own their artifact stores."""
    database = sqlite_path(uri)
    if database is None:
        return None
    return Path(artifacts).resolve() if artifacts is not None else database.parent / "mlartifacts"


class StoreError(RuntimeError):
    """The tracking store cannot be used; the message is one line naming the URI or the file."""


def sqlite_path(uri: str) -> Path | None:
    """The database file of an sqlite URI; None for other stores and in-memory sqlite."""
    if not uri.startswith("sqlite:"):
        return None
    database = make_url(uri).database
    return Path(database).resolve() if database and database != ":memory:" else None


@contextmanager
def store_lock(uri: str) -> Iterator[None]:
    """Hold the file lock of an sqlite store (``<db>.lock``; nothing for other stores)."""
    path = sqlite_path(uri)
    if path is None:
        yield
        return
    with FileLock(f"{path}.lock"):
        yield


@contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends (main thread only), then deliver the first one that came."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    held = {
        s: signal.signal(s, lambda signum, _: pending.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        for signum, handler in held.items():
            signal.signal(signum, handler)
        if pending:
            signal.raise_signal(pending[0])


def uninterrupted(call: Callable[..., T]) -> Callable[..., T]:
    """Hold SIGINT/SIGTERM during a call to a database store (not a server): an exception raised inside an
    SQLAlchemy session leaves its connection holding the database lock, and every later write of the process
    (ending the runs KILLED) then fails with "database is locked". The signal is delivered when the call ends."""

    @functools.wraps(call)
    def call_held(first: Any, *args: Any, **kwargs: Any) -> T:
        with held(first if isinstance(first, str) else first.uri):
            return call(first, *args, **kwargs)

    return call_held


def held(uri: str) -> AbstractContextManager[None]:
    return nullcontext() if uri.startswith(("http:", "https:")) else _signals_deferred()


@uninterrupted
def open_client(uri: str) -> MlflowClient:
    """An MLflow client; for sqlite under the store lock, as the first client creates and migrates the tables."""
    with store_lock(uri):
        return MlflowClient(tracking_uri=uri)


def _reason(error: BaseException) -> str:
    """One short line: the OS error inside a long MLflow/requests message, else the first line."""
    text = str(error)
    errno = re.search(r"\[Errno -?\d+\][^'\")\n]*", text)
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), type(error).__name__)
    return errno.group(0).strip() if errno else first[:200]


def open_store(uri: str) -> None:
    """Check that the store at ``uri`` answers, creating and migrating a new sqlite database once.

    A local sqlite store must live in an existing, writable directory (it is never created in a missing one) and
    be empty or an sqlite database; a server must answer within seconds (no retries for this check).

    Raises:
        StoreError: one line naming the URI or the file.
    """
    path = sqlite_path(uri)
    if path is not None:
        if not path.parent.is_dir():
            raise StoreError(
                f"tracking store {uri}: directory {path.parent} does not exist (create it first)"
            )
        try:
            tempfile.TemporaryFile(dir=path.parent).close()
            if path.exists():
                with path.open("rb+") as db:
                    head = db.read(16)
                if head and head != b"SQLite format 3\x00":
                    raise StoreError(f"tracking store {uri}: {path} is not an SQLite database")
        except OSError as error:
            raise StoreError(
                f"tracking store {uri}: cannot write {error.filename or path}: {error.strerror}"
            ) from None
    saved = {k: os.environ.get(k) for k in _HTTP_CHECK}  # the check only: jobs keep MLflow's retries
    if uri.startswith(("http:", "https:")):
        os.environ.update(_HTTP_CHECK)
    try:
        with held(uri):
            open_client(uri).search_experiments(max_results=1)
    except Exception as error:
        where = "tracking server" if uri.startswith(("http:", "https:")) else "tracking store"
        raise StoreError(f"{where} {uri} is not usable: {_reason(error)}") from None
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@uninterrupted
def child_runs(uri: str, parent_run_id: str) -> list[Run]:
    """The child runs of a parent run by name (the swept values), oldest first among equal names.

    By name, not by start time: a table aggregated from them then sums its seeds in the same order however the
    jobs were launched (two joblib workers, one lane, a resume), and agrees to the last bit."""
    client = open_client(uri)
    parent = client.get_run(parent_run_id)
    runs = client.search_runs(
        [parent.info.experiment_id],
        filter_string=f"tags.mlflow.parentRunId = '{parent_run_id}'",
        order_by=["attributes.start_time ASC"],
        max_results=10_000,
    )
    return sorted(runs, key=lambda run: run.info.run_name or "")  # stable: oldest first among equal names


@uninterrupted
def end_children(uri: str, parent_run_id: str, status: str = "KILLED") -> int:
    """End the children of a parent that are still RUNNING (their process was killed); returns how many."""
    client = open_client(uri)
    running = [r for r in child_runs(uri, parent_run_id) if r.info.status == "RUNNING"]
    for run in running:
        client.set_terminated(run.info.run_id, status=status)
    return len(running)


@uninterrupted
def find_run(uri: str, experiment: str, tags: Mapping[str, str]) -> Run | None:
    """The newest FINISHED run of ``experiment`` that carries all of ``tags``, or None."""
    conditions = [f"tags.{k} = '{v}'" for k, v in tags.items()] + ["attributes.status = 'FINISHED'"]
    return next(iter_runs(uri, experiment, " and ".join(conditions), max_results=1), None)


@uninterrupted
def iter_runs(uri: str, experiment: str, filter_string: str = "", max_results: int = 10_000) -> Iterator[Run]:
    """All runs of an experiment matching ``filter_string``, newest first (for report generation)."""
    client = open_client(uri)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return iter(())
    return iter(
        client.search_runs(
            [found.experiment_id],
            filter_string=filter_string,
            order_by=["attributes.start_time DESC"],
            max_results=max_results,
        )
    )


@uninterrupted
def list_artifacts(uri: str, run_id: str) -> list[str]:
    """Paths of the top-level artifacts of a run."""
    return [a.path for a in open_client(uri).list_artifacts(run_id)]


@uninterrupted
def download_artifact(uri: str, run_id: str, path: str, dst: str | Path) -> Path:
    """Download one artifact of a run into ``dst`` and return its local path."""
    return Path(open_client(uri).download_artifacts(run_id, path, str(dst)))
