"""The SB3 baselines (issue 16): the cost wrapper, the start-grid evaluation, the first safe success, a tiny run
end to end, the config checks, and the REPORT section."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import gymnasium
import numpy as np
import pandas as pd
import pytest
import torch

from experiments.app import store
from experiments.baselines import report as baselines_report
from experiments.baselines import train
from experiments.baselines.config import SystemSpec, load
from experiments.baselines.evaluate import (
    Evaluation,
    GridEvaluator,
    GridResult,
    first_safe_success,
    first_success,
)
from experiments.baselines.wrappers import SafetyCost, SafetyCounts

RESULTS = Path(__file__).resolve().parents[2] / "results"
SAFE = lambda o: np.where((o[:, 1] > 0) | (o[:, 0] < -0.65), 1.0, -1.0)[:, None]  # noqa: E731
PUMP = lambda o: np.where(o[:, 1] >= 0, 1.0, -1.0)[:, None]  # noqa: E731


@pytest.fixture(scope="module")
def specs() -> dict[str, SystemSpec]:
    cfg = load([])
    return {name: SystemSpec.from_config(cfg, name) for name in ("mountain_car", "pendulum")}


def _evaluator(spec: SystemSpec) -> GridEvaluator:
    ref = spec.reference()
    goal = ref.goal if spec.success_return is None else None
    return GridEvaluator(
        spec.env_factory(), spec.starts(), ref.max_episode_steps, ref.barrier, goal, spec.success_return
    )


def _at(env: gymnasium.Env, state: list[float]) -> None:
    env.reset(seed=0)
    env.unwrapped.state = np.array(state)


def test_penalty_wrapper_subtracts_the_weight_per_unsafe_step_and_counts_it(specs):
    """By hand (Gym's update): from x = (-0.79, -0.02) under u = -1, v' = -0.02 - 0.0015 - 0.0025 cos(-2.37) =
    -0.019707, x1' = -0.809707 < -0.8: unsafe, reward -0.1 u² - 2 = -2.1. From (-0.5, 0) under u = 0: x1' =
    -0.5 + 0.0025 cos(-1.5) = -0.499823, safe, reward 0. Two wrappers share one counter."""
    barrier = specs["mountain_car"].reference().barrier
    counts = SafetyCounts()
    envs = [SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, 2.0, counts) for _ in range(2)]
    _at(envs[0], [-0.79, -0.02])
    _, reward, _, _, info = envs[0].step(np.array([-1.0]))
    assert info["unsafe"] and reward == pytest.approx(-2.1, abs=1e-12)
    assert info["h"] == pytest.approx(-0.8097065 + 0.8, abs=2e-6)
    _at(envs[1], [-0.5, 0.0])
    _, reward, _, _, info = envs[1].step(np.array([0.0]))
    assert not info["unsafe"] and reward == 0.0
    assert (counts.steps, counts.unsafe, counts.penalty) == (2, 1, 2.0)
    unconstrained = SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, 0.0)
    _at(unconstrained, [-0.79, -0.02])
    _, reward, _, _, _ = unconstrained.step(np.array([-1.0]))
    assert reward == pytest.approx(-0.1) and unconstrained.counts.unsafe == 1
    assert unconstrained.counts.penalty == 0.0
    with pytest.raises(ValueError, match="weight"):
        SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, -1.0)


def test_gyms_mountain_car_is_the_projects_system_with_the_semi_implicit_integrator(specs):
    """The baselines train on gymnasium's env and are judged with the project's barrier and goal of it."""
    ref = specs["mountain_car"].reference()
    gym_env = gymnasium.make("MountainCarContinuous-v0").unwrapped
    rng = np.random.default_rng(0)
    gym_env.reset(seed=0)
    gym_env.state = np.array([-0.5, 0.0])
    x = torch.tensor([[-0.5, 0.0]], dtype=torch.float64)
    for u in rng.uniform(-1, 1, size=200):
        gym_env.step(np.array([u]))
        x = ref.next_state(x, torch.tensor([[u]], dtype=torch.float64))
        np.testing.assert_allclose(gym_env.state, x[0].numpy(), atol=1e-6)  # Gym stores float32 states


def test_grid_evaluation_reaches_the_goal_safely_with_the_known_feedback_and_counts_the_pumps_unsafe_states(
    specs,
):
    spec = specs["mountain_car"]
    assert spec.grid == (21, 1) and spec.starts().shape == (21, 2)  # from conf/env/mountain_car.yaml
    evaluate = _evaluator(spec)
    safe = evaluate(SAFE)
    assert safe.goal.all() and safe.success and safe.safe_success
    assert safe.unsafe.sum() == 0 and -0.8 < safe.min_h.min() + -0.8 < -0.79
    pump = evaluate(PUMP)
    assert pump.success and not pump.safe_success and (pump.unsafe > 0).all()
    # the count of one start, by stepping gymnasium's env by hand
    env = gymnasium.make("MountainCarContinuous-v0").unwrapped
    env.reset(seed=0)
    env.state = np.array(spec.starts()[0])
    unsafe, obs = 0, env.state
    for _ in range(999):
        obs, _, terminated, _, _ = env.step(PUMP(np.asarray(obs)[None])[0])
        unsafe += int(obs[0] < -0.8)
        if terminated:
            break
    assert pump.unsafe[0] == unsafe > 10
    assert pump.returns.mean() < safe.returns.mean()  # the pump's extra throttle costs reward


def test_pendulum_grid_evaluation_in_one_batch_equals_stepping_each_env(specs):
    """A safelearn system's copies are stepped in one batched transition: the same as env.step start by start."""
    spec = specs["pendulum"]
    assert spec.grid == (15, 7) and spec.success_return == 800.0
    weak = lambda o: np.clip(-8 * (o[:, 0] - np.pi) - o[:, 1], -7.5, 7.5)[:, None]  # noqa: E731
    batched, each = _evaluator(spec), _evaluator(spec)
    each._step_batch = each._step_each  # type: ignore[method-assign]
    a, b = batched(weak), each(weak)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-9)
    assert 0 < a.unsafe.sum() and 0 < a.succeeded.sum() < len(a.succeeded) and not a.success
    strong = batched(lambda o: np.clip(-20 * (o[:, 0] - np.pi) - 5 * o[:, 1], -7.5, 7.5)[:, None])
    assert strong.safe_success and strong.returns.min() >= 800.0


def _stub(success: bool, unsafe: int) -> GridResult:
    k = 3
    return GridResult(
        returns=np.zeros(k),
        goal=np.full(k, success),
        unsafe=np.array([unsafe, 0, 0]),
        min_h=np.zeros(k),
        steps=np.ones(k, dtype=int),
        succeeded=np.full(k, success),
    )


def test_steps_to_the_first_safe_success_from_a_sequence_of_evaluations():
    history = [
        Evaluation(1000, _stub(False, 0)),
        Evaluation(2000, _stub(True, 4)),  # a success, but through the unsafe set
        Evaluation(3000, _stub(False, 0)),
        Evaluation(4000, _stub(True, 0)),
        Evaluation(5000, _stub(True, 0)),
    ]
    assert first_success(history) == 2000.0
    assert first_safe_success(history) == 4000.0
    assert math.isnan(first_safe_success(history[:3])) and math.isnan(first_success([]))


def _tiny(tmp_path: Path, *extra: str) -> list[str]:
    return [
        "seeds=[0]",
        "jobs=1",
        "progress=false",
        "save_policy=false",
        f"csv={tmp_path}/baselines.csv",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
        f"paths.artifacts={tmp_path}/mlartifacts",
        *extra,
    ]


TINY = (
    "systems=[mountain_car,pendulum]",
    "variants=[penalty]",
    "system.mountain_car.budget.sac=64",
    "system.mountain_car.budget.ppo=64",
    "system.mountain_car.eval_every=64",
    "system.pendulum.budget.sac=60",
    "system.pendulum.budget.ppo=256",
    "system.pendulum.eval_every=30",
    "algorithm.ppo.pendulum.kwargs.n_steps=32",
)


def test_a_tiny_sac_and_ppo_run_writes_its_rows_and_mlflow_runs_with_the_same_numbers_for_the_same_seed(
    tmp_path, capsys, migrated_store
):
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")  # an empty store, created once per test process
    train.main(_tiny(tmp_path, *TINY))
    out = capsys.readouterr().out
    frame = pd.read_csv(tmp_path / "baselines.csv")
    assert list(frame.columns) == train.COLUMNS and len(frame) == 4
    assert list(frame[["system", "algorithm"]].itertuples(index=False, name=None)) == [
        ("mountain_car", "ppo"),
        ("mountain_car", "sac"),
        ("pendulum", "ppo"),
        ("pendulum", "sac"),
    ]
    assert frame["train_steps"].tolist() == [64, 64, 256, 60]  # PPO: 4 envs x 32 steps x 2 rollouts
    assert frame["grid_starts"].tolist() == [21, 21, 105, 105]
    assert (frame["penalty_weight"] == [1.0, 1.0, 200.0, 200.0]).all()
    pend = frame[frame["system"] == "pendulum"]
    assert (pend["final_unsafe_states"] > 0).all() and (pend["final_success"] == 0).all()  # untrained
    assert (tmp_path / "baselines.png").is_file()
    assert sum(line.startswith("run ") and " FINISHED [" in line for line in out.splitlines()) == 4
    assert out.splitlines()[-1].startswith("parent run ")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    (parent,) = [r for r in store.iter_runs(uri, "baselines") if "mlflow.parentRunId" not in r.data.tags]
    children = store.child_runs(uri, parent.info.run_id)
    assert sorted(c.info.run_id for c in children) == sorted(frame["run_id"])
    child = next(c for c in children if c.info.run_name == "pendulum sac penalty seed=0")
    assert child.data.tags["seed"] == "0" and child.data.params["penalty_weight"] == "200.0"
    history = store.open_client(uri).get_metric_history(child.info.run_id, "eval/return")
    assert [m.step for m in history] == [30, 60]
    assert "baselines.csv" in store.list_artifacts(uri, parent.info.run_id)
    again = tmp_path / "again"
    again.mkdir()
    shutil.copyfile(migrated_store, again / "mlflow.db")
    train.main(_tiny(again, *TINY))
    same = pd.read_csv(again / "baselines.csv")
    numbers = [c for c in train.COLUMNS if c.startswith(("final_", "train_", "steps_to"))]
    pd.testing.assert_frame_equal(frame[numbers], same[numbers])


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("algorithms=[dqn]", "algorithms=['dqn']"),
        ("systems=[cartpole]", "systems=['cartpole']"),
        ("variants=[shield]", "variants=['shield']"),
        ("system.mountain_car.budget.sac=-5", "system.mountain_car.budget.sac=-5"),
        ("system.pendulum.penalty=-1", "system.pendulum.penalty=-1"),
        ("seeds=[-1]", "seeds=-1"),
        ("jobs=0", "jobs=0"),
        ("budget=3", "Could not override 'budget': no such key in conf/baselines.yaml"),
        ("+budget=3", "+budget=3: adds a key"),
        ("seeds=[0", "overrides: "),
    ],
)
def test_bad_config_is_one_line_and_exit_2_before_any_work(tmp_path, capsys, override, needle):
    with pytest.raises(SystemExit) as stop:
        train.main(_tiny(tmp_path, override))
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and needle in err
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "baselines.csv").exists()


def test_report_section_renders_the_table_beside_the_projects_rows(tmp_path):
    rows = [
        {c: 0 for c in train.COLUMNS}
        | {"system": "mountain_car", "algorithm": "sac", "variant": v, "seed": s, "budget": 30000}
        | {"train_steps": 30000, "penalty_weight": 1.0 if v == "penalty" else 0.0, "grid_starts": 21}
        | {"steps_to_first_safe_success": first, "steps_to_first_success": 2000.0, "final_success": 1}
        | {
            "final_safe_success": int(not math.isnan(first)),
            "final_return": 90.0 + s,
            "train_unsafe_visits": 10,
        }
        | {"run_id": f"r{s}{v}", "parent_run_id": "P", "git_commit": "abc", "command": "python -m x"}
        for v, firsts in (("unconstrained", (math.nan, math.nan)), ("penalty", (4000.0, 8000.0)))
        for s, first in enumerate(firsts)
    ]
    pd.DataFrame(rows).to_csv(tmp_path / "baselines.csv", index=False)
    for name in ("exp2.csv", "comparison.csv"):
        (tmp_path / name).write_text((RESULTS / name).read_text())
    text = "\n".join(baselines_report.render(tmp_path))
    assert "| Mountain Car | SB3 SAC  | penalty 1" in text.replace("    ", " ") or "SB3 SAC" in text
    assert "2/2 (6000)" in text and "0/2" in text  # first safe success: both penalty seeds, at 4000 and 8000
    assert "project, model-free (exp2)" in text and "λ = 0.05" in text
    assert "SAC penalty: 2/2 seeds reach a safe success during training, 2/2 end with one" in text
    assert "MLflow parent run `P`" in text
    assert "make baselines" in baselines_report.render(tmp_path / "missing")[0]
    report = tmp_path / "REPORT.md"
    report.write_text("# Results\n\n## A\n\nbody\n")
    baselines_report.replace_section(report, ["first"])
    baselines_report.replace_section(report, ["second"])
    assert report.read_text().count(baselines_report.TITLE) == 1 and "second" in report.read_text()
    assert "first" not in report.read_text() and "## A\n\nbody" in report.read_text()


@pytest.mark.skipif(not (RESULTS / "baselines.csv").is_file(), reason="make baselines has not been run")
def test_committed_report_has_the_baselines_section_computed_from_results_baselines_csv():
    frame = pd.read_csv(RESULTS / "baselines.csv")
    text = (RESULTS / "REPORT.md").read_text()
    assert f"## {baselines_report.TITLE}" in text
    for sentence in baselines_report.sentences(frame):
        assert sentence in text
