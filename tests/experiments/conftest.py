"""Fixtures of the end-to-end tests: run.py against a store of its own in tmp_path, and the store's runs."""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
from harness import ROOT, Store, job_env, run_command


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
