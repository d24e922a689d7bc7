"""Fixtures of the end-to-end tests: run.py against a store of its own in tmp_path, and the store's runs."""

from __future__ import annotations

import importlib.util
import shutil
import signal
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
from harness import ROOT, Store, job_env, run_command

from experiments.app import store as tracking_store


@pytest.fixture(scope="session")
def migrated_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An empty store created and migrated once per test process (MLflow's table creation takes ~2 s)."""
    path = tmp_path_factory.mktemp("template") / "mlflow.db"
    tracking_store.open_store(f"sqlite:///{path}")
    return path


@pytest.fixture
def store(tmp_path: Path, migrated_store: Path) -> Store:
    """The default store of run.py under SAFELEARN_ROOT=tmp_path, already created and empty (a copy of
    `migrated_store`); `fresh_store` is one that does not exist yet."""
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    return Store(f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "mlflow.db")


@pytest.fixture
def fresh_store(tmp_path: Path) -> Store:
    """The default store of run.py under SAFELEARN_ROOT=tmp_path, not created yet (run.py creates it)."""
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


@pytest.fixture
def cli(tmp_path, monkeypatch, capsys):
    """Call run.py's `cli` with SAFELEARN_ROOT=tmp_path; returns (exit code, non-empty stderr lines)."""
    spec = importlib.util.spec_from_file_location("safelearn_run", ROOT / "run.py")
    entry = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(entry)
    monkeypatch.setenv("SAFELEARN_ROOT", str(tmp_path))
    for key in ("MLFLOW_TRACKING_URI", "SAFELEARN_PARENT_RUN", "SAFELEARN_SWEPT"):
        monkeypatch.delenv(key, raising=False)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def call(*args: str) -> tuple[int, list[str]]:
        capsys.readouterr()
        with pytest.raises(SystemExit) as done:
            entry.cli(list(args))
        return done.value.code, [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]

    yield call
    for signum, handler in handlers.items():  # cli() makes SIGINT/SIGTERM raise; give pytest its own back
        signal.signal(signum, handler)
