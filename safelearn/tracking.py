"""Experiment tracking: the only module of safelearn that imports mlflow.

A `Tracker` records one run: the resolved config (flattened params, and the YAML as an artifact), the git commit
and the seed as tags, metrics buffered in memory and written with ``log_batch``, and artifacts (text, tables,
figures). Used as a context manager it always ends the run: FINISHED on success, FAILED when the body raises,
KILLED on Ctrl-C, so no run is left RUNNING.

Store resolution (`resolve_tracking_uri`): an explicit ``uri`` (``tracking.uri=...``), else the environment
variable ``MLFLOW_TRACKING_URI``, else an embedded sqlite store ``mlflow.db`` in the project directory. A tracking
server (``http://host:5000``) or a database URI works the same way.

The store is checked and created once, before any run (`open_store`): a missing or unwritable directory, a file
that is not an sqlite database or a server that does not answer (within seconds, not MLflow's minutes of retries)
raise `StoreError`, one line naming the URI or the file. MLflow creates and migrates a fresh sqlite database on
the first client that opens it, and two first clients at once corrupt it, so every client of an sqlite store is
opened under a file lock beside the database (`store_lock`, ``<db>.lock``). SIGINT and SIGTERM are held during
every call to a database store (they are delivered when it returns): a migration is never cut halfway, and an
interrupted SQLAlchemy session cannot leave the database locked for the writes that end the runs KILLED.

A multirun is one parent run with one child per job: the launching process creates the store and the parent
(`start_parent`), and passes the parent's id to the jobs through the environment variable ``SAFELEARN_PARENT_RUN``
(`PARENT_ENV`), which every joblib/submitit worker inherits. Children carry the ``mlflow.parentRunId`` tag. When
a job's process is killed its run cannot end itself; the launching process ends the children still RUNNING
(`end_children`). A job can reuse an earlier run (`find_run`) by copying its metrics and artifacts
(`Tracker.copy_from`).

`MemoryTracker` has the same interface and keeps everything in memory, for tests and library use without a store.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import signal
import subprocess
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Collection, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager, nullcontext
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import mlflow
from filelock import FileLock
from mlflow.entities import Metric, Param, Run, RunTag
from mlflow.tracking import MlflowClient
from sqlalchemy.engine import make_url

T = TypeVar("T")
PARENT_ENV = "SAFELEARN_PARENT_RUN"
_HTTP_CHECK = {"MLFLOW_HTTP_REQUEST_MAX_RETRIES": "0", "MLFLOW_HTTP_REQUEST_TIMEOUT": "5"}
_MAX_METRICS_PER_BATCH = 1000
_MAX_PARAMS_PER_BATCH = 100
_MAX_PARAM_LENGTH = 6000


def resolve_tracking_uri(uri: str | None, default_db: str | Path) -> str:
    """The store to use: explicit ``uri``, else $MLFLOW_TRACKING_URI, else ``sqlite:///<default_db>``."""
    if uri:
        return str(uri)
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    return f"sqlite:///{Path(default_db).resolve()}"


def git_commit(cwd: str | Path | None = None) -> tuple[str, bool]:
    """The current git commit and whether the work tree has uncommitted changes (``("unknown", False)`` if none)."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=cwd,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        return sha, bool(dirty)
    except (OSError, subprocess.SubprocessError):
        return "unknown", False


def code_version(cwd: str | Path | None = None, exclude: Collection[str] = ()) -> str:
    """The code a run used: the commit, plus a digest of the uncommitted changes to tracked files (outside the
    ``exclude`` paths) if there are any."""
    sha, dirty = git_commit(cwd)
    if not dirty or sha == "unknown":
        return sha
    spec = ["--", ".", *(f":(exclude){p}" for p in exclude)]
    try:
        diff = subprocess.run(
            ["git", "diff", "HEAD", "--binary", *spec], cwd=cwd, capture_output=True, check=True, timeout=60
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return f"{sha}+unknown-changes"
    return f"{sha}+{hashlib.sha256(diff).hexdigest()[:12]}" if diff else sha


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


def _uninterrupted(call: Callable[..., T]) -> Callable[..., T]:
    """Hold SIGINT/SIGTERM during a call to a database store (not a server): an exception raised inside an
    SQLAlchemy session leaves its connection holding the database lock, and every later write of the process
    (ending the runs KILLED) then fails with "database is locked". The signal is delivered when the call ends."""

    @functools.wraps(call)
    def held(first: Any, *args: Any, **kwargs: Any) -> T:
        with _held(first if isinstance(first, str) else first.uri):
            return call(first, *args, **kwargs)

    return held


def _held(uri: str) -> AbstractContextManager[None]:
    return nullcontext() if uri.startswith(("http:", "https:")) else _signals_deferred()


@_uninterrupted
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
        with _held(uri):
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


def flatten(config: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Flatten a nested mapping into ``{"a.b.c": "value"}`` strings, as MLflow params are strings."""
    out: dict[str, str] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{name}."))
        else:
            text = json.dumps(value) if isinstance(value, list | tuple) else str(value)
            out[name] = text[:_MAX_PARAM_LENGTH]
    return out


class MemoryTracker:
    """A tracker that keeps params, tags, metrics and artifacts in memory (tests, notebooks)."""

    runs: ClassVar[dict[str, MemoryTracker]] = {}  # every MemoryTracker by run id, for `read_text`

    def __init__(self) -> None:
        self.params: dict[str, str] = {}
        self.tags: dict[str, str] = {}
        self.metrics: dict[str, list[tuple[int, float]]] = {}
        self.artifacts: dict[str, Any] = {}
        self.status = "RUNNING"
        self.run_id = f"memory-{uuid.uuid4().hex}"
        MemoryTracker.runs[self.run_id] = self

    def log_params(self, params: Mapping[str, Any]) -> None:
        self.params.update(flatten(params))

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        self.tags.update({k: str(v) for k, v in tags.items()})

    def log_metrics(self, metrics: Mapping[str, float], step: int = 0) -> None:
        for key, value in metrics.items():
            self.metrics.setdefault(key, []).append((int(step), float(value)))

    def log_text(self, text: str, artifact_file: str) -> None:
        self.artifacts[artifact_file] = text

    def log_figure(self, figure: Any, artifact_file: str) -> None:
        self.artifacts[artifact_file] = figure

    def log_artifact(self, local_path: str | Path, artifact_path: str | None = None) -> None:
        self.artifacts[str(Path(artifact_path or "") / Path(local_path).name)] = Path(local_path)

    def log_bytes(self, data: bytes, artifact_file: str) -> None:
        self.artifacts[artifact_file] = data

    def read_text(self, run_id: str, artifact_file: str) -> str:
        """A text artifact of any MemoryTracker run (the children of a sweep in tests)."""
        return MemoryTracker.runs[run_id].artifacts[artifact_file]

    def flush(self) -> None:
        """Nothing is buffered."""

    def end(self, status: str = "FINISHED") -> None:
        self.status = status

    def __enter__(self) -> MemoryTracker:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        self.end(status_for(exc_type))


def status_for(exc_type: type[BaseException] | None) -> str:
    """The status of a run whose body raised ``exc_type``: FINISHED (none), KILLED (an interrupt), else FAILED."""
    if exc_type is None:
        return "FINISHED"
    return "KILLED" if issubclass(exc_type, KeyboardInterrupt) else "FAILED"


class Tracker:
    """One MLflow run, written through `MlflowClient` with buffered metrics (`log_batch`).

    Args:
        uri: tracking URI (see `resolve_tracking_uri`).
        experiment: MLflow experiment name; created on first use.
        run_name: the run's display name.
        artifact_root: where a new experiment stores artifacts when the store is a local sqlite file
            (``<root>/<experiment>``); ignored for servers, which own their artifact stores.
        parent_run_id: make this run a child of that run (multirun jobs).
        tags: extra tags.
        flush_every: buffered metric count that triggers a write.
    """

    def __init__(
        self,
        uri: str,
        experiment: str,
        run_name: str | None = None,
        artifact_root: str | Path | None = None,
        parent_run_id: str | None = None,
        tags: Mapping[str, Any] | None = None,
        flush_every: int = 1000,
    ) -> None:
        self.uri = uri
        all_tags = {k: str(v) for k, v in (tags or {}).items()}
        if parent_run_id:
            all_tags["mlflow.parentRunId"] = parent_run_id
        with _held(uri):
            self.client = open_client(uri)
            self.experiment_id = ensure_experiment(self.client, experiment, uri, artifact_root)
            run = self.client.create_run(self.experiment_id, run_name=run_name, tags=all_tags)
        self.run_id: str = run.info.run_id
        self.status = "RUNNING"
        self._buffer: list[Metric] = []
        self._flush_every = flush_every

    @_uninterrupted
    def log_params(self, params: Mapping[str, Any]) -> None:
        items = [Param(k, v) for k, v in flatten(params).items()]
        for i in range(0, len(items), _MAX_PARAMS_PER_BATCH):
            self.client.log_batch(self.run_id, params=items[i : i + _MAX_PARAMS_PER_BATCH])

    @_uninterrupted
    def set_tags(self, tags: Mapping[str, Any]) -> None:
        items = [RunTag(k, str(v)) for k, v in tags.items()]
        for i in range(0, len(items), _MAX_PARAMS_PER_BATCH):
            self.client.log_batch(self.run_id, tags=items[i : i + _MAX_PARAMS_PER_BATCH])

    def log_metrics(self, metrics: Mapping[str, float], step: int = 0) -> None:
        """Buffer metrics (NaN and inf are kept: MLflow stores them); written by `flush`."""
        now = int(time.time() * 1000)
        self._buffer.extend(Metric(k, float(v), now, int(step)) for k, v in metrics.items())
        if len(self._buffer) >= self._flush_every:
            self.flush()

    @_uninterrupted
    def flush(self) -> None:
        while self._buffer:
            chunk, self._buffer = (
                self._buffer[:_MAX_METRICS_PER_BATCH],
                self._buffer[_MAX_METRICS_PER_BATCH:],
            )
            self.client.log_batch(self.run_id, metrics=chunk)

    @_uninterrupted
    def log_text(self, text: str, artifact_file: str) -> None:
        self.client.log_text(self.run_id, text, artifact_file)

    @_uninterrupted
    def log_figure(self, figure: Any, artifact_file: str) -> None:
        self.client.log_figure(self.run_id, figure, artifact_file)

    @_uninterrupted
    def log_artifact(self, local_path: str | Path, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.run_id, str(local_path), artifact_path)

    @_uninterrupted
    def log_bytes(self, data: bytes, artifact_file: str) -> None:
        """A binary artifact (e.g. a saved policy) under ``artifact_file``."""
        path = Path(artifact_file)
        with tempfile.TemporaryDirectory() as tmp:
            (Path(tmp) / path.name).write_bytes(data)
            self.client.log_artifact(
                self.run_id,
                str(Path(tmp) / path.name),
                str(path.parent) if path.parent != Path(".") else None,
            )

    @_uninterrupted
    def read_text(self, run_id: str, artifact_file: str) -> str:
        """A text artifact of any run in this store (the children of a sweep)."""
        with tempfile.TemporaryDirectory() as tmp:
            return Path(self.client.download_artifacts(run_id, artifact_file, tmp)).read_text()

    @_uninterrupted
    def copy_from(self, run_id: str, skip: Collection[str] = ()) -> None:
        """Copy another run's metric histories and artifacts (but the top-level artifacts in ``skip``) here."""
        for key in self.client.get_run(run_id).data.metrics:
            self._buffer.extend(self.client.get_metric_history(run_id, key))
        self.flush()
        with tempfile.TemporaryDirectory() as tmp:
            for item in self.client.list_artifacts(run_id):
                if item.path in skip:
                    continue
                local = self.client.download_artifacts(run_id, item.path, tmp)
                if item.is_dir:
                    self.client.log_artifacts(self.run_id, local, item.path)
                else:
                    self.client.log_artifact(self.run_id, local)

    @property
    @_uninterrupted
    def artifact_uri(self) -> str:
        return self.client.get_run(self.run_id).info.artifact_uri

    @_uninterrupted
    def end(self, status: str = "FINISHED") -> None:
        """Flush and terminate the run (idempotent)."""
        if self.status != "RUNNING":
            return
        try:
            self.flush()
        finally:
            self.client.set_terminated(self.run_id, status=status)
            self.status = status

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        self.end(status_for(exc_type))


def ensure_experiment(
    client: MlflowClient, name: str, uri: str, artifact_root: str | Path | None = None
) -> str:
    """The id of experiment ``name``, created (with a local artifact location for sqlite stores) if missing."""
    found = client.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    location = None
    if artifact_root is not None and uri.startswith("sqlite:"):
        location = (Path(artifact_root).resolve() / name).as_uri()
    try:
        return client.create_experiment(name, artifact_location=location)
    except mlflow.exceptions.MlflowException:
        # Another process created it between our lookup and create.
        found = client.get_experiment_by_name(name)
        if found is None:
            raise
        return found.experiment_id


def start_parent(
    uri: str,
    experiment: str,
    run_name: str,
    artifact_root: str | Path | None,
    tags: Mapping[str, Any],
) -> Tracker:
    """Create the store and the parent run of a multirun in the launching process; export its id to jobs."""
    parent = Tracker(uri, experiment, run_name=run_name, artifact_root=artifact_root, tags=tags)
    os.environ[PARENT_ENV] = parent.run_id
    return parent


@_uninterrupted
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


@_uninterrupted
def end_children(uri: str, parent_run_id: str, status: str = "KILLED") -> int:
    """End the children of a parent that are still RUNNING (their process was killed); returns how many."""
    client = open_client(uri)
    running = [r for r in child_runs(uri, parent_run_id) if r.info.status == "RUNNING"]
    for run in running:
        client.set_terminated(run.info.run_id, status=status)
    return len(running)


@_uninterrupted
def find_run(uri: str, experiment: str, tags: Mapping[str, str]) -> Run | None:
    """The newest FINISHED run of ``experiment`` that carries all of ``tags``, or None."""
    conditions = [f"tags.{k} = '{v}'" for k, v in tags.items()] + ["attributes.status = 'FINISHED'"]
    return next(iter_runs(uri, experiment, " and ".join(conditions), max_results=1), None)


@_uninterrupted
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


@_uninterrupted
def list_artifacts(uri: str, run_id: str) -> list[str]:
    """Paths of the top-level artifacts of a run."""
    return [a.path for a in open_client(uri).list_artifacts(run_id)]


@_uninterrupted
def download_artifact(uri: str, run_id: str, path: str, dst: str | Path) -> Path:
    """Download one artifact of a run into ``dst`` and return its local path."""
    return Path(open_client(uri).download_artifacts(run_id, path, str(dst)))
