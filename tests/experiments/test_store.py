"""The store is created and migrated once: first runs started together on a fresh store all end FINISHED."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from harness import ROOT, job_env, run_command

pytestmark = pytest.mark.e2e


@pytest.mark.slow
def test_three_first_runs_at_once_on_a_fresh_store_all_finish(tmp_path, fresh_store):
    store = fresh_store
    assert not store.path.exists()
    procs = [
        subprocess.Popen(
            run_command("env=pendulum", "explorer=random", "episodes=1", "horizon=20", f"seed={seed}"),
            cwd=ROOT,
            env=job_env(tmp_path),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for seed in range(3)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [err[-2000:] for _, err in outs]
    runs = store.runs()
    assert sorted(r.data.tags["seed"] for r in runs) == ["0", "1", "2"]
    assert all(r.info.status == "FINISHED" for r in runs)


def test_with_another_store_in_mlflow_tracking_uri_the_artifacts_go_beside_it(tmp_path, migrated_store):
    """Not into the project's mlartifacts/ (which `make clean-runs` deletes): where the tracking URI says."""
    root, elsewhere = tmp_path / "project", tmp_path / "elsewhere"
    root.mkdir()
    elsewhere.mkdir()
    shutil.copyfile(migrated_store, elsewhere / "mlflow.db")
    out = subprocess.run(
        run_command("env=pendulum", "explorer=random", "episodes=1", "horizon=20"),
        cwd=ROOT,
        env=job_env(root, MLFLOW_TRACKING_URI=f"sqlite:///{elsewhere / 'mlflow.db'}"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    (config,) = (elsewhere / "mlartifacts" / "rollout").glob("*/artifacts/config.yaml")
    assert "seed: 0" in config.read_text()
    assert not (root / "mlartifacts").exists() and not (root / "mlflow.db").exists()
