"""The policy-optimiser contract, parametrised over every optimiser config in conf/optimizer (a new one is tested
the moment its YAML exists), and a toy optimiser that plugs in with one class and one YAML, nothing else."""

from __future__ import annotations

import functools
import io
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from experiments.app import config, runner
from experiments.app.config import check_command_line
from experiments.app.schema import group_options
from experiments.app.tracking import MemoryTracker
from safelearn.agents import load_policy, save_policy
from safelearn.agents.networks import GaussianActor, LinearCritic
from safelearn.agents.optimizers.actor_critic import ActorCriticOptimizer
from safelearn.agents.optimizers.base import PolicyOptimizer
from safelearn.agents.policy import rbf_policy
from safelearn.agents.sources import DataSource, LearnedModel, TrueSystem
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv
from safelearn.models.oracle import OracleModel
from safelearn.seeding import Streams

OPTIMIZERS = [name for name in group_options("optimizer") if name != "none"]
SMALL = {  # the smallest budget each needs to do something
    "cma": [  # warm_every=1: a search on every call (the systems search on a schedule of iterations)
        "optimizer.generations=2",
        "optimizer.popsize=4",
        "optimizer.starts=2",
        "optimizer.horizon=30",
        "optimizer.warm_every=1",
    ],
    "actor_critic": ["optimizer.rollouts=2"],
    "actor_critic_tuned": ["optimizer.rollouts=2"],
}


class ToyOptimizer(PolicyOptimizer):
    """Moves the policy's mean bias by ``step`` per improvement, after one batched rollout from the source."""

    def __init__(self, env, streams, policy, step: float = 0.25) -> None:
        super().__init__(policy(env=env, streams=streams))
        self.step = step

    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        roll = source.rollout(self.policy.mean_action, source.starts(2), horizon=5)
        with torch.no_grad():
            self.policy.mean_head.bias += self.step
        self.history.append({"iteration": 1.0, "step": float(len(self.history) + 1), "toy/bias": 1.0})
        return {"policy/return": float((roll.rewards * roll.alive).sum(0).mean())}


def context(name: str, *overrides: str, experiment: str = "exp3") -> runner.Context:
    (cfg,) = check_command_line(
        [f"+experiment={experiment}", f"optimizer={name}", *SMALL.get(name, []), *overrides]
    )
    return runner.build(cfg)


def model_source(ctx: runner.Context, horizon: int = 30) -> LearnedModel:
    return LearnedModel(ctx.env, OracleModel(ctx.env), horizon, ctx.streams.numpy("rollout_starts"))


def true_source(ctx: runner.Context, horizon: int = 30) -> TrueSystem:
    rng = ctx.streams.numpy("rollout_starts")
    return TrueSystem(ctx.env, OracleModel(ctx.env), horizon, rng, reset_seeds=lambda e: 100 + e)


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_every_optimizer_improves_the_policy_it_owns_from_either_source(name):
    ctx = context(name)
    optimizer = ctx.optimizer
    assert isinstance(optimizer, PolicyOptimizer) and isinstance(optimizer.policy, GaussianActor)
    features = optimizer.policy.features
    x = torch.tensor([[-0.5, 0.0], [-0.7, 0.02]], dtype=torch.float64)
    before = optimizer.policy.mean_action(x)
    for make in (model_source, true_source):
        source = make(ctx)
        metrics = optimizer.improve(source, ctx.constraint)
        assert metrics and all("/" in k and isinstance(v, float) for k, v in metrics.items()), metrics
        assert all(math.isfinite(v) for k, v in metrics.items() if not k.startswith("search/best")), metrics
        if isinstance(source, LearnedModel):
            assert source.steps == 0 and source.unsafe_visits == 0  # the model costs no true-system data
        else:
            assert source.steps > 0  # every true-system step the optimiser took is counted
    assert optimizer.policy.features is features  # the same frozen feature map: the artifact stays loadable
    assert not torch.equal(optimizer.policy.mean_action(x), before)  # it did improve something
    assert optimizer.lam is None or optimizer.lam >= 0
    assert isinstance(optimizer.state_dict(), dict)


@pytest.mark.parametrize("name", OPTIMIZERS)
def test_every_optimizer_gives_the_same_policy_for_the_same_seed_and_saves_it(name, tmp_path):
    policies = []
    for _ in range(2):
        ctx = context(name, "seed=4")
        ctx.optimizer.improve(model_source(ctx), ctx.constraint)
        policies.append(ctx.optimizer.policy)
    x = torch.tensor([[-0.55, 0.01], [-0.45, -0.02]], dtype=torch.float64)
    assert torch.equal(policies[0].mean_action(x), policies[1].mean_action(x))
    buffer = io.BytesIO()
    save_policy(buffer, policies[0], policies[0].features, {"optimizer": name})
    (tmp_path / "policy.pt").write_bytes(buffer.getvalue())
    actor, _, meta = load_policy(tmp_path / "policy.pt")
    assert torch.equal(actor.mean_action(x), policies[0].mean_action(x)) and meta["optimizer"] == name


def test_a_toy_optimizer_plugs_in_with_one_class_and_one_yaml(tmp_path, monkeypatch):
    """Nothing but a YAML naming the class: the runner builds it, Experiments 2 and 3 run it, the artifact loads."""
    conf = tmp_path / "conf"
    shutil.copytree(config.CONF_DIR, conf)
    (conf / "optimizer" / "toy.yaml").write_text(
        f"defaults:\n  - policy: rbf\n  - _self_\n_target_: {__name__}.ToyOptimizer\n_partial_: true\nstep: 0.5\n"
    )
    monkeypatch.setattr(config, "CONF_DIR", Path(conf))
    tiny = ["episodes=1", "horizon=20", "task.n_init=30", "task.explore_horizon=10", "optimizer=toy"]
    for experiment in ("exp2", "exp3"):
        (cfg,) = check_command_line([f"+experiment={experiment}", *tiny])
        ctx, tracker = runner.build(cfg), MemoryTracker()
        assert isinstance(ctx.optimizer, ToyOptimizer) and ctx.optimizer.step == 0.5
        summary = runner.build_task(cfg.task)(ctx, tracker)
        assert summary["summary/eval_starts"] == 21.0
        assert [s for s, _ in tracker.metrics["toy/bias"]] == [1]  # its inner progress is logged
        assert "search.csv" in tracker.artifacts
        (tmp_path / "policy.pt").write_bytes(tracker.artifacts["policy.pt"])
        actor, _, meta = load_policy(tmp_path / "policy.pt")
        assert meta["optimizer"] == "ToyOptimizer"
        torch.testing.assert_close(actor.mean_head.bias, ctx.optimizer.policy.mean_head.bias)
        assert math.isnan(summary["summary/lam"])  # no multiplier: none is reported


def _actor_critic(**kwargs) -> ActorCriticOptimizer:
    env = MountainCarEnv()
    policy = functools.partial(rbf_policy, low=[-1.2, -0.07], high=[0.6, 0.07], n_features=40)
    return ActorCriticOptimizer(env, Streams(0), policy, actor_lr=1e-3, critic_lr=1e-2, **kwargs)


def _spy_updates(optimizer: ActorCriticOptimizer) -> list[dict]:
    calls, update = [], optimizer.agent.update_on_features

    def spy(phi, phi_next, x, u, reward, terminal, c, lam, constraint=None):
        calls.append({"b": x.shape[0], "c": c.clone(), "lam": lam})
        return update(phi, phi_next, x, u, reward, terminal, c, lam, constraint=constraint)

    optimizer.agent.update_on_features = spy
    return calls


def test_the_actor_critic_multiplier_ascends_on_the_share_of_violating_steps_of_each_source():
    """multiplier="auto": after each improve λ ← max(0, λ + lr·(rate − budget)), rate the share of the
    iteration's updated steps with c ≥ 0 (as the updates were given them), from the model (``rollouts``
    rollouts, ``epochs`` passes) and from the true system; every update of an iteration is given that
    iteration's λ, starting from ``lam``. ζ = 0.35 makes some steps of either source violate and some not."""
    horizon, lr, budget = 10, 2.0, 0.1
    optimizer = _actor_critic(
        lam=0.3, multiplier="auto", multiplier_lr=lr, violation_budget=budget, rollouts=3, epochs=2
    )
    calls = _spy_updates(optimizer)
    constraint = ChanceConstraint(0.95, 0.35)
    env, expected = MountainCarEnv(), 0.3
    sources = [
        LearnedModel(env, OracleModel(env), horizon, np.random.default_rng(0)),
        TrueSystem(env, OracleModel(env), 15, np.random.default_rng(1), reset_seeds=lambda e: 100 + e),
    ]
    for source in sources:
        calls.clear()
        metrics = optimizer.improve(source, constraint)
        assert all(call["lam"] == pytest.approx(expected, abs=1e-12) for call in calls)
        passed = calls
        if isinstance(source, LearnedModel):  # 3 rollouts that run the horizon, two passes over them
            assert [call["b"] for call in calls] == [3] * (2 * horizon)
            passed = calls[:horizon]
        c = torch.cat([call["c"] for call in passed])
        rate = float((~(c < 0)).double().mean())
        assert 0 < rate < 1
        expected = max(0.0, expected + lr * (rate - budget))
        assert optimizer.lam == pytest.approx(expected, abs=1e-12)
        assert metrics["policy/lam"] == pytest.approx(expected, abs=1e-12)


def test_the_actor_critic_draws_the_critic_from_its_own_stream():
    """The critic's initial weights come from the run's "critic" stream, not a copy of the actor's."""
    optimizer = _actor_critic()
    critic = LinearCritic(optimizer.policy.features, seed=Streams(0).integer("critic"))
    assert torch.equal(optimizer.agent.critic.value_head.weight, critic.value_head.weight)
    assert not torch.equal(optimizer.agent.critic.value_head.weight, optimizer.policy.mean_head.weight)
