"""End to end through run.py: a run lands in MLflow with its config, metrics and commit; bad input leaves none."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("env_name", ["mountain_car", "pendulum"])
def test_first_run_is_tracked(run_py, store, env_name):
    out = run_py(f"env={env_name}", "explorer=random", "episodes=2", "horizon=50")
    assert out.returncode == 0, out.stderr
    (run,) = store.runs()
    assert run.info.status == "FINISHED"
    assert run.data.params["episodes"] == "2"
    assert run.data.params["env._target_"].endswith(
        "PendulumEnv" if env_name == "pendulum" else "MountainCarEnv"
    )
    assert run.data.tags["seed"] == "0" and len(run.data.tags["git_commit"]) >= 7
    for key in ("rollout/return", "rollout/steps", "rollout/goal", "rollout/unsafe_visits"):
        assert key in run.data.metrics
    history = store.client().get_metric_history(run.info.run_id, "rollout/steps")
    assert [m.step for m in history] == [0, 1]
    (summary,) = [ln for ln in out.stdout.splitlines() if ln.startswith("run ")]  # the run says what it did
    assert run.info.run_id in summary and "FINISHED" in summary and store.uri in summary
    assert "rollout/mean_return=" in summary
    assert run.info.run_name == f"env={env_name} explorer=random episodes=2 horizon=50"


def test_bad_input_exits_with_one_line_and_no_run(run_py, store):
    out = run_py("p=1.5")
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert lines == ["error: p=1.5: must be in the open interval (0, 1)"]
    assert store.runs() == []


@pytest.mark.slow
def test_multirun_with_joblib_is_one_parent_with_finished_children(run_py, store):
    out = run_py(
        "-m",
        "env=mountain_car,pendulum",
        "explorer=random",
        "episodes=1",
        "horizon=20",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
    )
    assert out.returncode == 0, out.stderr
    (parent,) = store.parents()
    children = store.children()
    assert parent.info.status == "FINISHED" and len(children) == 2
    assert {c.data.tags["mlflow.parentRunId"] for c in children} == {parent.info.run_id}
    assert all(c.info.status == "FINISHED" and "rollout/return" in c.data.metrics for c in children)
    # named by the swept values, children by their overrides; a swept tag lists its values
    assert parent.info.run_name == "env=mountain_car,pendulum explorer=random episodes=1 horizon=20"
    assert sorted(c.info.run_name for c in children) == ["env=mountain_car", "env=pendulum"]
    assert parent.data.tags["env"] == "MountainCarEnv,PendulumEnv" and parent.data.tags["model"] == "mvgp"
    assert out.stdout.splitlines()[-1].startswith(f"sweep {parent.info.run_id} ")


@pytest.mark.slow
def test_a_zeta_sweep_assembles_its_table_and_the_report_renders_it(tmp_path, run_py, store):
    tiny = ["task.n_pairs=60", "task.n_init=30", "model.iterations=5"]
    out = run_py("-m", "+experiment=exp1", "zeta=0.1,1", *tiny)
    assert out.returncode == 0, out.stderr
    (parent,) = store.parents()
    assert parent.info.status == "FINISHED" and parent.info.run_name.startswith("exp1 zeta=0.1,1 ")
    assert {"table4_3.csv", "table4_3.md"} <= {
        a.path for a in store.client().list_artifacts(parent.info.run_id)
    }
    assert "table4_3.md" in out.stdout.splitlines()[-1]  # the last line says where the table is
    for child in store.children(parent):
        assert {"model/fit_failed", "model/stopped_early"} <= set(child.data.metrics)
    results = tmp_path / "results"
    report = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.report",
            "--uri",
            store.uri,
            "--out",
            results,
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert report.returncode == 0, report.stderr
    text = (results / "REPORT.md").read_text()
    assert "At ζ = 0.1, p = 0.95 (mvgp): admitted unsafe pairs" in text
    table = pd.read_csv(results / "table4_3.csv")
    assert list(table["zeta"]) == [0.1, 1.0] and list(table["admit_safe (thesis)"]) == [33.0, 0.0]
    assert (results / "table4_3.png").exists() and (results / "table4_3_pairs.png").exists()
    assert "no finished sweep found" in text  # the sections this store has no sweep for say so
