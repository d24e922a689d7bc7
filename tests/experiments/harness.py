"""Plain helpers of the end-to-end tests (fixtures in conftest.py): run.py's command and environment, a store."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from mlflow.entities import Run
from mlflow.tracking import MlflowClient

from experiments.app import numerics, store

ROOT = Path(__file__).resolve().parents[2]


def job_env(root: Path, **extra: str) -> dict[str, str]:
    """The environment of a run.py process whose paths (store, outputs) live under ``root``; without the pinned
    numerics (`experiments.app.numerics`), which run.py sets itself."""
    env = {**os.environ, "SAFELEARN_ROOT": str(root), **extra}
    for key in ("MLFLOW_TRACKING_URI", "SAFELEARN_PARENT_RUN", "SAFELEARN_SWEPT", *numerics.PINNED):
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
        client = self.client()
        ids = [e.experiment_id for e in client.search_experiments()]
        return list(client.search_runs(ids, max_results=1000)) if ids else []

    def parents(self) -> list[Run]:
        return [r for r in self.runs() if "mlflow.parentRunId" not in r.data.tags]

    def children(self, parent: Run | None = None) -> list[Run]:
        kids = [r for r in self.runs() if "mlflow.parentRunId" in r.data.tags]
        return [r for r in kids if parent is None or r.data.tags["mlflow.parentRunId"] == parent.info.run_id]

    def client(self) -> MlflowClient:
        """A client under the store's lock: opening a store that run.py is creating must not race with it."""
        return store.open_client(self.uri)
