"""End to end through run.py: a run lands in MLflow with its config, metrics and commit; bad input leaves none."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from experiments import report, report_exp1

ROOT = Path(__file__).resolve().parents[2]


def run_py(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "SAFELEARN_ROOT": str(tmp_path)}
    env.pop("MLFLOW_TRACKING_URI", None)
    env.pop("SAFELEARN_PARENT_RUN", None)
    return subprocess.run(
        [sys.executable, str(ROOT / "run.py"), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def all_runs(tmp_path: Path) -> list:
    db = tmp_path / "mlflow.db"
    if not db.exists():
        return []
    client = MlflowClient(tracking_uri=f"sqlite:///{db}")
    ids = [e.experiment_id for e in client.search_experiments()]
    return list(client.search_runs(ids, max_results=1000)) if ids else []


@pytest.mark.parametrize("env_name", ["mountain_car", "pendulum"])
def test_first_run_is_tracked(tmp_path, env_name):
    out = run_py(tmp_path, f"env={env_name}", "explorer=random", "episodes=2", "horizon=50")
    assert out.returncode == 0, out.stderr
    (run,) = all_runs(tmp_path)
    assert run.info.status == "FINISHED"
    assert run.data.params["episodes"] == "2"
    assert run.data.params["env._target_"].endswith(
        "PendulumEnv" if env_name == "pendulum" else "MountainCarEnv"
    )
    assert run.data.tags["seed"] == "0" and len(run.data.tags["git_commit"]) >= 7
    for key in ("rollout/return", "rollout/steps", "rollout/goal", "rollout/unsafe_visits"):
        assert key in run.data.metrics
    history = MlflowClient(tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}").get_metric_history(
        run.info.run_id, "rollout/steps"
    )
    assert [m.step for m in history] == [0, 1]


@pytest.mark.parametrize("bad", ["p=1.5", "zeta=-1", "env=nope", "typo_key=1", "env.alpha=abc"])
def test_bad_input_exits_with_one_line_and_no_run(tmp_path, bad):
    out = run_py(tmp_path, bad)
    assert out.returncode != 0
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    key = bad.split("=")[0].split(".")[0]  # a bad constructor argument is reported by its group
    assert len(lines) == 1 and lines[0].startswith(f"error: {key}")
    assert all_runs(tmp_path) == []


@pytest.mark.slow
def test_multirun_with_joblib_is_one_parent_with_finished_children(tmp_path):
    out = run_py(
        tmp_path,
        "-m",
        "env=mountain_car,pendulum",
        "explorer=random",
        "episodes=1",
        "horizon=20",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
    )
    assert out.returncode == 0, out.stderr
    runs = all_runs(tmp_path)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    assert len(children) == 2
    assert {c.data.tags["mlflow.parentRunId"] for c in children} == {parents[0].info.run_id}
    assert all(c.info.status == "FINISHED" and "rollout/return" in c.data.metrics for c in children)


@pytest.mark.slow
def test_a_zeta_sweep_assembles_its_table_and_the_report_renders_it(tmp_path, monkeypatch):
    command = "+experiment=exp1 zeta=0.1,1 seed=0,1 task.n_pairs=60 task.n_init=30 model.iterations=5"
    out = run_py(tmp_path, "-m", *command.split(), "hydra/launcher=joblib", "hydra.launcher.n_jobs=2")
    assert out.returncode == 0, out.stderr
    (parent,) = [r for r in all_runs(tmp_path) if "mlflow.parentRunId" not in r.data.tags]
    assert parent.info.status == "FINISHED"
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    assert {"table4_3.csv", "table4_3.md"} <= {
        a.path for a in MlflowClient(uri).list_artifacts(parent.info.run_id)
    }
    section = report.Section(
        "exp1", command, "table4_3.csv", "table4_3", "T", report_exp1.table_section("mvgp")
    )
    missing = report.Section(
        "exp1", "+experiment=exp1", "table4_3.csv", "x", "M", report_exp1.table_section("mvgp")
    )
    monkeypatch.setattr(report, "sections", lambda: [section, missing])
    results = tmp_path / "results"
    text = report.write_report(uri, results).read_text()
    assert "At ζ = 0.1, p = 0.95 (mvgp, 2 seeds): admitted unsafe pairs" in text
    table = pd.read_csv(results / "table4_3.csv")
    assert list(table["zeta"]) == [0.1, 1.0] and list(table["admit_safe (thesis)"]) == [33.0, 0.0]
    assert list(table["n_seeds"]) == [2, 2]
    assert (results / "table4_3.png").exists() and (results / "table4_3_pairs.png").exists()
    assert "seeds 0, 1" in text
    assert "no finished sweep of this command" in text  # a section whose exact command has no sweep says so
