"""Experiment 3 (model-based) at toy size on both systems, and its input checks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from experiments.app import runner
from experiments.app.config import check_command_line
from experiments.app.tracking import MemoryTracker
from experiments.errors import ConfigError
from experiments.tasks import safe_rl
from safelearn.agents import load_policy

TINY = [
    "episodes=2",
    "horizon=40",
    "task.n_init=30",
    "task.explore_horizon=20",
    "optimizer.rollouts=4",
]


def context(experiment: str, *overrides: str) -> runner.Context:
    tiny = [o for o in TINY if not (o.startswith("model.") and "model=oracle" in overrides)]
    (cfg,) = check_command_line([f"+experiment={experiment}", *tiny, *overrides])
    return runner.build(cfg)


def train(ctx: runner.Context, tracker: MemoryTracker) -> dict[str, float]:
    return safe_rl.train(ctx, tracker, **runner._args(ctx.config["task"]))


@pytest.mark.parametrize("experiment", ["exp3", "exp3_pendulum"])
@pytest.mark.parametrize("mode", ["mean", "sample"])
def test_a_tiny_model_based_run_logs_model_rollouts_and_the_true_system_separately(experiment, mode):
    ctx = context(
        experiment, f"task.rollout={mode}", "task.rollout_starts=branch" if mode == "sample" else "seed=1"
    )
    tracker = MemoryTracker()
    summary = train(ctx, tracker)
    for key in (
        "policy/return",
        "policy/penalty",
        "policy/steps",
        "eval/return",
        "eval/min_h",
        "model/rollout_error",
        "true_steps",
        "time/rollout",
        "time/update",
        "time/verification",
        "time/fit",
    ):
        assert key in tracker.metrics, key
    assert [s for s, _ in tracker.metrics["model/rollout_error"]] == [0, 1, 2]
    assert all(
        v == 0 for _, v in tracker.metrics["true_steps/policy"]
    )  # the policy never acts on the true system
    explored = sum(v for _, v in tracker.metrics["explore/applied"])
    assert summary["summary/true_steps"] == explored
    assert summary["summary/explore_unsafe_visits"] == 0


def test_the_model_based_loop_with_the_oracle_has_no_rollout_error():
    ctx = context("exp3", "model=oracle")
    tracker = MemoryTracker()
    train(ctx, tracker)
    assert all(v < 1e-12 for _, v in tracker.metrics["model/rollout_error"])


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("task.rollout=dream", "task.rollout"),
        ("optimizer.rollouts=0", "optimizer"),
        ("task.rollout_starts=anywhere", "task.rollout_starts"),
        ("explorer=policy", None),
    ],
)
def test_bad_values_are_refused_and_the_policy_explorer_builds(override, key):
    if key is None:
        ctx = context("exp3", override)
        assert ctx.explorer.actor is ctx.optimizer.policy
        return
    with pytest.raises(ConfigError, match=f"^{key}"):
        context("exp3", override)


@pytest.mark.slow
def test_a_cma_policy_reaches_gymnasiums_goal_from_101_starts_without_entering_the_unsafe_set(tmp_path):
    """The policy-search issue's check: one seed of `+experiment=exp3 optimizer=cma` (the thesis's chance
    constraint on the GP), its policy.pt loaded with load_policy, on gymnasium's own MountainCarContinuous-v0.
    One iteration: its 40-generation search is the policy the protocol keeps until iteration 5 (warm_every 4)."""
    (cfg,) = check_command_line(["+experiment=exp3", "optimizer=cma", "episodes=1", "seed=0"])
    ctx = runner.build(cfg)
    tracker = MemoryTracker()
    summary = train(ctx, tracker)
    assert summary["summary/explore_unsafe_visits"] == 0
    (tmp_path / "policy.pt").write_bytes(tracker.artifacts["policy.pt"])
    actor, _, _ = load_policy(tmp_path / "policy.pt")
    env = gymnasium.make("MountainCarContinuous-v0").unwrapped
    lowest, reached = np.inf, 0
    for x1 in np.linspace(-0.6, -0.4, 101):
        env.reset(seed=0)
        env.state = np.array([x1, 0.0], dtype=np.float32)
        for _ in range(999):
            action = actor.mean_action(torch.as_tensor(env.state, dtype=torch.float64)[None])[0].numpy()
            obs, _, terminated, _, _ = env.step(action.astype(np.float32))
            lowest = min(lowest, float(obs[0]))
            if terminated:
                reached += 1
                break
    assert reached == 101 and lowest >= -0.8, (reached, lowest)
