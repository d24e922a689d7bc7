"""End to end through run.py: a run lands in MLflow with its config, metrics and commit; bad input leaves none."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from experiments.app import numerics
from experiments.report import exp1 as report_exp1
from experiments.report import write as report
from safelearn.envs import SYSTEMS

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.e2e  # every test runs run.py in a subprocess


@pytest.mark.parametrize("env_name", sorted(SYSTEMS))
def test_first_run_is_tracked(run_py, store, env_name):
    out = run_py(f"env={env_name}", "explorer=random", "episodes=2", "horizon=50")
    assert out.returncode == 0, out.stderr
    (run,) = store.runs()
    assert run.info.status == "FINISHED"
    assert run.data.params["episodes"] == "2"
    assert run.data.params["env._target_"].endswith(SYSTEMS[env_name].__name__)
    assert run.data.tags["seed"] == "0" and len(run.data.tags["git_commit"]) >= 7
    # run.py pinned the numerics itself (job_env leaves them out) and the run records them
    pins = {f"env.{key}": value for key, value in numerics.pinned({}).items()}
    assert pins["env.MKL_CBWR"] == "AUTO,STRICT" and {k: run.data.tags[k] for k in pins} == pins
    assert run.data.tags["env.OMP_NUM_THREADS"] == "1" and run.data.tags["torch.num_threads"] == "1"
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


def test_the_closing_line_of_a_policy_run_leads_with_safety(run_py, store):
    """The issue's command as printed: its closing line names safe success and unsafe visits first, and a
    success only after its safe success."""
    out = run_py("+experiment=exp2", "episodes=1", "seed=0")
    assert out.returncode == 0, out.stderr[-3000:]
    (line,) = [ln for ln in out.stdout.splitlines() if ln.startswith("run ")]
    keys = [item.split("=")[0] for item in line.split(": ", 1)[1].split(" | ")[0].split(", ")]
    assert keys[0] == "summary/eval_safe_success" and "summary/eval_unsafe_visits" in keys, line
    assert keys.index("summary/eval_unsafe_starts") < keys.index("summary/eval_return"), line
    if "summary/eval_success" in keys:
        assert keys.index("summary/eval_safe_success") < keys.index("summary/eval_success")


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
def test_a_zeta_sweep_assembles_its_table_and_the_report_renders_it(tmp_path, run_py, store, monkeypatch):
    command = "+experiment=exp1 zeta=0.1,1 seed=0,1 task.n_pairs=60 task.n_init=30"
    out = run_py("-m", *command.split())  # the basic launcher: a joblib exp1 sweep is test_scale_out's
    assert out.returncode == 0, out.stderr
    (parent,) = store.parents()
    assert parent.info.status == "FINISHED" and parent.info.run_name.startswith("exp1 zeta=0.1,1 ")
    assert {"table4_3.csv", "table4_3.md"} <= {
        a.path for a in store.client().list_artifacts(parent.info.run_id)
    }
    assert "table4_3.md" in out.stdout.splitlines()[-1]  # the last line says where the table is
    for child in store.children(parent):
        assert {"model/fit_failed", "model/stopped_early"} <= set(child.data.metrics)
    assert parent.data.tags["experiment_file"] == "exp1"  # what the report finds a sweep by
    # a sweep with overrides beyond its experiment file is not the report's Table 4.3 ...
    assert report.find_parent(store.uri, "exp1", "exp1", "table4_3.csv") is None
    # ... but its table renders as the section would render the sweep of the file
    section = report.Section(
        "exp1", "exp1", "table4_3.csv", "table4_3", "T", report_exp1.table_section("mvgp")
    )
    missing = report.Section("exp1", "exp1_p", "table4_4.csv", "x", "M", report_exp1.table_section("mvgp"))
    monkeypatch.setattr(report, "sections", lambda: [section, missing])
    monkeypatch.setattr(
        report, "find_parent", lambda uri, experiment, sweep, artifact: parent if sweep == "exp1" else None
    )
    results = tmp_path / "results"
    text = report.write_report(store.uri, results).report.read_text()
    assert "At ζ = 0.1, p = 0.95 (mvgp, 2 seeds): admitted unsafe pairs" in text
    table = pd.read_csv(results / "table4_3.csv")
    assert list(table["zeta"]) == [0.1, 1.0] and list(table["admit_safe (thesis)"]) == [33.0, 0.0]
    assert list(table["n_seeds"]) == [2, 2]
    assert (results / "table4_3.png").exists() and (results / "table4_3_pairs.png").exists()
    assert "seeds 0, 1" in text
    # a section whose sweep is not in the store says so, and names its command
    assert "(no finished sweep of `python run.py -m +experiment=exp1_p` found in the store)" in text


TINY_RL = ["episodes=2", "horizon=60", "task.n_init=30", "task.explore_horizon=20"]


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["exp2", "exp3"])
def test_a_policy_optimisation_sweep_leaves_its_table_and_figures(run_py, store, experiment):
    # the basic launcher: the jobs run in the run.py process (joblib workers: test_multirun_with_joblib, scale-out)
    out = run_py(
        "-m",
        f"+experiment={experiment}",
        "seed=0",  # the sweep is over lam (2 jobs); seeds are summed by assemble (tests of exp2, exp3)
        *TINY_RL,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    (parent,) = store.parents()
    children = store.children(parent)
    assert parent.info.status == "FINISHED" and all(c.info.status == "FINISHED" for c in children)
    assert len(children) == 2  # lam = 0, 0.05
    name = experiment
    artifacts = {a.path for a in store.client().list_artifacts(parent.info.run_id)}
    assert {f"{name}.csv", f"{name}.md", f"{name}_returns.png", f"{name}_trajectories_0.png"} <= artifacts
    for child in children:
        assert {"policy/return", "eval/return", "eval/min_h", "true_steps", "summary/eval_goal"} <= set(
            child.data.metrics
        )
        assert "policy.pt" in {a.path for a in store.client().list_artifacts(child.info.run_id)}
