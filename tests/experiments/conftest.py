"""Helpers of the end-to-end tests: run.py against a store of its own in tmp_path, and the store's runs."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from mlflow.entities import Run
from mlflow.tracking import MlflowClient

ROOT = Path(__file__).resolve().parents[2]


def job_env(root: Path, **extra: str) -> dict[str, str]:
    """The environment of a run.py process whose paths (store, outputs) live under ``root``."""
    env = {**os.environ, "SAFELEARN_ROOT": str(root), "OMP_NUM_THREADS": "1", **extra}
    for key in ("MLFLOW_TRACKING_URI", "SAFELEARN_PARENT_RUN", "SAFELEARN_SWEPT"):
        if key not in extra:
            env.pop(key, None)
    return env


def run_command(*args: str) -> list[str]:
    return [sys.executable, str(ROOT / "run.py"), *args]


class Store:
    """The runs of one tracking store."""

    def __init__(self, uri: str, path: Path | None = None) -> None:
        self.uri, self.path = uri, path

    def runs(self) -> list[Run]:
        if self.path is not None and not self.path.exists():
            return []
        client = MlflowClient(tracking_uri=self.uri)
        ids = [e.experiment_id for e in client.search_experiments()]
        return list(client.search_runs(ids, max_results=1000)) if ids else []

    def parents(self) -> list[Run]:
        return [r for r in self.runs() if "mlflow.parentRunId" not in r.data.tags]

    def children(self, parent: Run | None = None) -> list[Run]:
        kids = [r for r in self.runs() if "mlflow.parentRunId" in r.data.tags]
        return [r for r in kids if parent is None or r.data.tags["mlflow.parentRunId"] == parent.info.run_id]

    def client(self) -> MlflowClient:
        return MlflowClient(tracking_uri=self.uri)


@pytest.fixture
def store(tmp_path: Path) -> Store:
    """The default store of run.py under SAFELEARN_ROOT=tmp_path."""
    return Store(f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "mlflow.db")


@pytest.fixture
def run_py(tmp_path: Path) -> Callable[..., subprocess.CompletedProcess[str]]:
    """Run run.py to the end with SAFELEARN_ROOT=tmp_path; keyword arguments extend the environment."""

    def run(*args: str, timeout: float = 600, **extra: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            run_command(*args),
            cwd=ROOT,
            env=job_env(tmp_path, **extra),
            capture_output=True,
            text=True,
            timeout=timeout,
        )

    return run
