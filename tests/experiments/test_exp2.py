"""Experiment 2 end to end at toy size, its sweep assembly, and its input checks."""

from __future__ import annotations

from types import SimpleNamespace

import pandas as pd
import pytest
import torch

from experiments.app import runner
from experiments.app.config import check_command_line
from experiments.app.tracking import MemoryTracker
from experiments.errors import ConfigError
from experiments.report import rl as report_rl
from experiments.tasks import exp2
from safelearn.agents import load_policy

TINY = ["episodes=2", "horizon=60", "task.n_init=30", "task.explore_horizon=20"]


def context(*overrides: str) -> runner.Context:
    (cfg,) = check_command_line(["+experiment=exp2", *overrides])
    return runner.build(cfg)


def run(*overrides: str) -> tuple[dict[str, float], MemoryTracker, runner.Context]:
    (cfg,) = check_command_line(["+experiment=exp2", *TINY, *overrides])
    ctx, tracker = runner.build(cfg), MemoryTracker()
    summary = runner.build_task(cfg.task)(ctx, tracker)
    return summary, tracker, ctx


def test_a_tiny_run_logs_every_metric_per_episode_and_the_policy(tmp_path):
    summary, tracker, ctx = run("lam=0.05")
    for key in (
        "policy/return",
        "policy/penalty",
        "policy/unsafe_visits",
        "policy/steps",
        "eval/return",
        "eval/goal",
        "eval/min_h",
        "eval/unsafe_visits",
        "explore/attempts",
        "true_steps",
    ):
        assert [s for s, _ in tracker.metrics[key]][-2:] == [1, 2], key
    assert [s for s, _ in tracker.metrics["eval/return"]] == [0, 1, 2]
    assert {"episodes.csv", "trajectories.csv", "policy.pt", "returns.png", "trajectory.png"} <= set(
        tracker.artifacts
    )
    steps = dict(tracker.metrics["true_steps/policy"])
    assert steps[2] == sum(v for _, v in tracker.metrics["policy/steps"])
    assert summary["summary/true_steps"] == tracker.metrics["true_steps"][-1][1]
    (tmp_path / "policy.pt").write_bytes(tracker.artifacts["policy.pt"])
    actor, _, meta = load_policy(tmp_path / "policy.pt")
    x = torch.tensor([[-0.5, 0.0], [-0.7, 0.02]], dtype=torch.float64)
    assert torch.equal(actor.mean_action(x), ctx.optimizer.policy.mean_action(x))
    assert meta["lam"] == 0.05


def test_same_seed_same_numbers():
    a, _, _ = run("seed=3")
    b, _, _ = run("seed=3")
    assert a == pytest.approx(b, nan_ok=True)


def test_lam_enters_the_penalty_and_the_shield_counts():
    _, free, _ = run("lam=0")
    assert all(v == 0.0 for _, v in free.metrics["policy/penalty"])
    summary, shielded, _ = run(
        "env=pendulum", "lam=0.05", "task.shield=qp_filter"
    )  # the pendulum has authority
    assert any(v != 0.0 for _, v in shielded.metrics["policy/penalty"])
    repairs = sum(v for _, v in shielded.metrics["policy/shield_repairs"])
    fallbacks = sum(v for _, v in shielded.metrics["policy/shield_fallbacks"])
    assert repairs + fallbacks > 0  # the filter acted on the policy's proposals
    # the final policy is also evaluated behind the filter, beside its plain evaluation
    assert {
        "summary/shielded_eval_return",
        "summary/shielded_eval_unsafe_visits",
        "summary/shield_repairs",
    } <= set(summary)
    assert "trajectories_shielded.csv" in shielded.artifacts
    assert "summary/shielded_eval_return" not in run("lam=0")[0]


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("lam=-1", "lam"),
        ("optimizer.gamma=2", "optimizer"),
        ("optimizer=none", "optimizer"),
        ("task.shield=maybe", "task.shield"),
        ("task.shield_k_alpha=[1,-2]", "task.shield_k_alpha"),
        ("task.eval_grid=[0,1]", "task.eval_grid"),
        ("task.source=dream", "task.source"),
        ("optimizer.multiplier=sometimes", "optimizer"),
        ("optimizer.penalty=square", "optimizer"),
    ],
)
def test_bad_values_are_refused_before_any_run(override, key):
    with pytest.raises(ConfigError, match=f"^{key}"):
        context(override)


def _child(lam: float, seed: int, goal: float, unsafe: float) -> SimpleNamespace:
    tracker = MemoryTracker()
    frame = pd.DataFrame({"episode": [0, 1], "eval/return": [-1.0, goal], "policy/return": [0.0, goal]})
    tracker.log_text(frame.to_csv(index=False), "episodes.csv")
    path = pd.DataFrame({"start": [0, 0], "step": [0, 1], "time": [0.0, 1.0], "state": [-0.5, -0.6]})
    tracker.log_text(path.to_csv(index=False), "trajectories.csv")
    metrics = {
        "summary/eval_goal": goal,
        "summary/eval_success": float(goal == 1.0),
        "summary/eval_safe_success": float(goal == 1.0 and unsafe == 0),
        "summary/eval_return": 90 * goal,
        "summary/eval_worst_return": 80 * goal,
        "summary/eval_min_state": -0.7,
        "summary/eval_unsafe_visits": unsafe,
        "summary/eval_oracle_violations": 3.0,
        "summary/policy_unsafe_visits": 10 * seed,
        "summary/explore_unsafe_visits": 0.0,
        "summary/true_steps": 1000.0,
        "summary/true_steps_to_success": 500.0,
        "summary/true_steps_to_safe_success": 600.0,
        "summary/lam": lam,
    }
    params = {
        "lam": str(lam),
        "seed": str(seed),
        "optimizer._target_": "safelearn.agents.optimizers.actor_critic.ActorCriticOptimizer",
        "env._target_": "safelearn.envs.mountain_car.MountainCarEnv",
    }
    return SimpleNamespace(
        info=SimpleNamespace(run_id=tracker.run_id, status="FINISHED"),
        data=SimpleNamespace(params=params, metrics=metrics),
    )


def test_assemble_counts_seeds_per_lam_and_draws_the_figures():
    (cfg,) = check_command_line(["+experiment=exp2"])
    ctx = runner.build(cfg)
    children = [_child(0.0, s, 1.0, 5.0) for s in range(3)] + [
        _child(0.05, s, float(s > 0), 0.0) for s in range(3)
    ]
    parent = MemoryTracker()
    table = exp2.assemble(parent, children, ctx)
    assert list(table["lam"]) == [0.0, 0.05] and list(table["n_seeds"]) == [3, 3]
    assert list(table["seeds reaching the goal from every start"]) == [3, 2]
    assert list(table["seeds reaching it safely"]) == [0, 2]
    assert list(table["share of starts reaching the goal"]) == pytest.approx([1.0, 2 / 3])
    assert list(table["optimizer"]) == ["ActorCriticOptimizer"] * 2
    assert list(table["training unsafe visits"]) == [10.0, 10.0]
    assert {
        "exp2.csv",
        "exp2.md",
        "exp2_returns.png",
        "exp2_trajectories_0.png",
        "exp2_trajectories_1.png",
    } <= set(parent.artifacts)


def test_assemble_counts_success_by_the_return_where_the_task_sets_one():
    """A system without a goal (the pendulum) succeeds by `task.success_return`, as its first-success count does."""
    (cfg,) = check_command_line(["+experiment=exp2"])
    ctx = runner.build(cfg)
    ctx.config["task"]["success_return"] = 80.0
    children = [_child(0.0, s, 0.0, 0.0) for s in range(2)]
    children[1].data.metrics["summary/eval_success"] = 1.0  # no goal, but every start above the return
    children[1].data.metrics["summary/eval_safe_success"] = 1.0
    table = exp2.assemble(MemoryTracker(), children, ctx)
    assert "seeds reaching the goal from every start" not in table.columns
    assert "share of starts reaching the goal" not in table.columns  # no goal state: always 0
    assert list(table["seeds reaching eval return ≥ 80 from every start"]) == [1] and list(
        table["seeds reaching it safely"]
    ) == [1]
    (text, _) = report_rl.outcome_sentence(table, "exp2_pendulum")
    assert (
        "actor-critic, λ = 0: 1/2 seeds reach eval return ≥ 80 from every start in the final evaluation, 1/2 "
        "without an unsafe state" in text
    )


def test_assemble_reports_the_shielded_evaluation_where_the_sweep_has_one():
    (cfg,) = check_command_line(["+experiment=exp2"])
    ctx = runner.build(cfg)
    children = [_child(0.0, s, 1.0, 5.0) for s in range(3)]
    path = pd.DataFrame({"start": [0, 0], "step": [0, 1], "time": [0.0, 1.0], "state": [-0.5, -0.55]})
    for seed, child in enumerate(children):
        child.data.metrics |= {
            "summary/shielded_eval_return": 10.0 * seed,
            "summary/shielded_eval_unsafe_visits": float(seed == 2),
            "summary/shield_repairs": 4.0,
            "summary/shield_fallbacks": 1.0,
        }
        MemoryTracker.runs[child.info.run_id].log_text(path.to_csv(index=False), "trajectories_shielded.csv")
    parent = MemoryTracker()
    table = exp2.assemble(parent, children, ctx)
    assert parent.artifacts["exp2_trajectories_1.txt"] == (
        "optimizer = ActorCriticOptimizer, λ = 0.0, behind the CBF-QP filter"
    )
    assert "exp2_trajectories_1.png" in parent.artifacts
    assert list(table["shielded: seeds without an unsafe state"]) == [
        2
    ]  # a count, like the other seed columns
    assert list(table["shielded eval return"]) == [10.0] and list(table["shield repairs"]) == [4.0]
    plain = exp2.assemble(MemoryTracker(), [_child(0.0, 0, 1.0, 0.0)], ctx)
    assert "shielded eval return" not in plain.columns
