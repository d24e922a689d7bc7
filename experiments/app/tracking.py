"""Experiment tracking: one MLflow run per `Tracker` (the library never imports mlflow; the application does).

A `Tracker` records one run: the resolved config (flattened params, and the YAML as an artifact), the git commit
and the seed as tags, metrics buffered in memory and written with ``log_batch``, and artifacts (text, tables,
figures). Used as a context manager it always ends the run: FINISHED on success, FAILED when the body raises,
KILLED on Ctrl-C, so no run is left RUNNING.

Where the store is, how it is opened and queried: `experiments.app.store`.

A multirun is one parent run with one child per job: the launching process creates the store and the parent
(`start_parent`), and passes the parent's id to the jobs through the environment variable ``SAFELEARN_PARENT_RUN``
(`PARENT_ENV`), which every joblib/submitit worker inherits. Children carry the ``mlflow.parentRunId`` tag. When
a job's process is killed its run cannot end itself; the launching process ends the children still RUNNING
(`store.end_children`). A job can reuse an earlier run (`store.find_run`) by copying its metrics and artifacts
(`Tracker.copy_from`).

`MemoryTracker` has the same interface and keeps everything in memory, for tests and tasks run without a store.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import tempfile
import time
import uuid
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any, ClassVar

import mlflow
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from experiments.app.store import artifact_root as artifact_root_of
from experiments.app.store import held, open_client, uninterrupted

PARENT_ENV = "SAFELEARN_PARENT_RUN"
_MAX_METRICS_PER_BATCH = 1000
_MAX_PARAMS_PER_BATCH = 100
_MAX_PARAM_LENGTH = 6000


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
            (``<root>/<experiment>``; None: ``mlartifacts/`` beside the database); ignored for servers, which own
            their artifact stores.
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
        with held(uri):
            self.client = open_client(uri)
            self.experiment_id = ensure_experiment(self.client, experiment, uri, artifact_root)
            run = self.client.create_run(self.experiment_id, run_name=run_name, tags=all_tags)
        self.run_id: str = run.info.run_id
        self.status = "RUNNING"
        self._buffer: list[Metric] = []
        self._flush_every = flush_every

    @uninterrupted
    def log_params(self, params: Mapping[str, Any]) -> None:
        items = [Param(k, v) for k, v in flatten(params).items()]
        for i in range(0, len(items), _MAX_PARAMS_PER_BATCH):
            self.client.log_batch(self.run_id, params=items[i : i + _MAX_PARAMS_PER_BATCH])

    @uninterrupted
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

    @uninterrupted
    def flush(self) -> None:
        while self._buffer:
            chunk, self._buffer = (
                self._buffer[:_MAX_METRICS_PER_BATCH],
                self._buffer[_MAX_METRICS_PER_BATCH:],
            )
            self.client.log_batch(self.run_id, metrics=chunk)

    @uninterrupted
    def log_text(self, text: str, artifact_file: str) -> None:
        self.client.log_text(self.run_id, text, artifact_file)

    @uninterrupted
    def log_figure(self, figure: Any, artifact_file: str) -> None:
        self.client.log_figure(self.run_id, figure, artifact_file)

    @uninterrupted
    def log_artifact(self, local_path: str | Path, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.run_id, str(local_path), artifact_path)

    @uninterrupted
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

    @uninterrupted
    def read_text(self, run_id: str, artifact_file: str) -> str:
        """A text artifact of any run in this store (the children of a sweep)."""
        with tempfile.TemporaryDirectory() as tmp:
            return Path(self.client.download_artifacts(run_id, artifact_file, tmp)).read_text()

    @uninterrupted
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
    @uninterrupted
    def artifact_uri(self) -> str:
        return self.client.get_run(self.run_id).info.artifact_uri

    @uninterrupted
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
    """The id of experiment ``name``, created if missing: for an sqlite store with its artifact location in
    `store.artifact_root` (``artifact_root``, else ``mlartifacts/`` beside the database)."""
    found = client.get_experiment_by_name(name)
    if found is not None:
        return found.experiment_id
    root = artifact_root_of(uri, artifact_root)
    location = (root / name).as_uri() if root is not None else None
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
