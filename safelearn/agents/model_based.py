"""Policy optimisation on the learned model: Algorithm 3/4, lines 2–5.

    2  sample T steps from the GP with π_{θ,n−1}:  x_{t+1} = x_t + dt·F̂(x_t)ū_t, F̂ the posterior mean or a draw
    3  store {x_t, u_t, x_{t+1}, r_{t+1}} in D_model (b rollouts at once, `safelearn.agents.sources.LearnedModel`)
    4  compute c⁽ʳ⁾(x, u) (3.7) for every pair of D_model (one batched `cbc_form` over all visited states)
    5  update π_θ with the surrogate (3.13): for t = 0..T−1 one batched actor-critic step on the b transitions of
       step t that are still alive (Algorithm 1's update, b parallel rollouts), repeated for `epochs` passes.

The actions are the policy's raw samples (the log-probability is of the sample; the model and c see the
box-clipped action, as the true system would). Rollouts start from ``starts``, drawn by the source: the
initial-state distribution (the thesis) or states visited on the true system (branched rollouts, the standard
remedy for compounding model error).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import torch
from torch import Tensor

from safelearn.agents.actor_critic import ActorCritic
from safelearn.agents.sources import LearnedModel
from safelearn.chance import ChanceConstraint
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.models.rollout import Rollout
from safelearn.safety import SetForm


class ModelUpdate(NamedTuple):
    """What one model-based policy update did: per-rollout means of the model returns and penalties, the
    share of model steps with c ≥ 0, the model-predicted unsafe steps, and the time spent in each part."""

    ret: float
    penalty: float
    steps: float
    goal: float
    unsafe_visits: float
    violation_rate: float
    c_failed: int
    n_failed: int
    seconds: dict[str, float]

    def metrics(self, prefix: str = "policy") -> dict[str, float]:
        out = {
            f"{prefix}/return": self.ret,
            f"{prefix}/penalty": self.penalty,
            f"{prefix}/steps": self.steps,
            f"{prefix}/goal": self.goal,
            f"{prefix}/unsafe_visits": self.unsafe_visits,
            f"{prefix}/violation_rate": self.violation_rate,
            f"{prefix}/c_failed": float(self.c_failed),
            f"{prefix}/rollouts_failed": float(self.n_failed),
        }
        return out | {f"time/{k}": v for k, v in self.seconds.items()}


def sampled_rollout(
    agent: ActorCritic, source: LearnedModel, starts: Tensor, generator: torch.Generator
) -> tuple[Rollout, Tensor]:
    """Lines 2–3: rollouts of the stochastic policy on the model; returns them and the raw samples (T, b, m)."""
    samples: list[Tensor] = []

    def policy(x: Tensor) -> Tensor:
        u = agent.actor.sample(x, generator)
        samples.append(u)
        return u

    roll = source.rollout(policy, starts)
    raw = torch.zeros_like(roll.actions)
    running = torch.ones(starts.shape[0], dtype=torch.bool)  # the rollouts the policy was called on at step t
    for t, u in enumerate(samples):
        raw[t, running.nonzero().squeeze(1)] = u
        running = roll.alive[t] & ~roll.terminated[t]
    return roll, raw


def model_policy_update(
    agent: ActorCritic,
    source: LearnedModel,
    constraint: ChanceConstraint,
    starts: Tensor,
    *,
    lam: float,
    generator: torch.Generator,
    epochs: int = 1,
) -> ModelUpdate:
    """Algorithm 3, lines 2–5, from the b states ``starts`` (module docstring); ``generator`` is the policy's
    sampling noise."""
    if not isinstance(epochs, int) or epochs < 1:
        raise ArgumentError(f"epochs must be an int >= 1; got {epochs!r}")
    env = source.env
    clock = {"rollout": time.perf_counter()}
    roll, raw = sampled_rollout(agent, source, starts, generator)  # lines 2-3
    clock["verification"] = time.perf_counter()
    pairs = _model_pairs(constraint, source, roll)  # line 4
    clock["update"] = time.perf_counter()
    penalty = torch.zeros(roll.alive.shape[1], dtype=torch.float64)
    c_failed = sum(_update_pass(agent, env, roll, raw, pairs, lam, penalty) for _ in range(epochs))  # line 5
    clock["end"] = time.perf_counter()
    alive = roll.alive  # (T, b)
    T, b = alive.shape
    h = env.barriers.min_h(roll.states[1:][alive])
    goal = env.goal(roll.states[1:].reshape(-1, env.n)).reshape(T, b) & alive
    names = list(clock)
    c_flat = pairs.c[alive]
    return ModelUpdate(
        ret=float((roll.rewards * alive).sum(0).mean()),
        penalty=float(penalty.mean()) / epochs,
        steps=float(alive.sum(0).double().mean()),
        goal=float(goal.any(0).double().mean()),
        unsafe_visits=float((h < 0).sum()) / b,
        violation_rate=float((c_flat >= 0).double().mean()) if c_flat.numel() else 0.0,
        c_failed=c_failed,
        n_failed=roll.n_failed,
        seconds={names[i]: clock[names[i + 1]] - clock[names[i]] for i in range(len(names) - 1)},
    )


class _ModelPairs(NamedTuple):
    """The pairs of D_model: the cone form of their states (N rows), c⁽ʳ⁾ (T, b) (+inf where not alive), the
    row of each (t, rollout) in the form (T, b) (−1 where not alive) and the chance constraint."""

    form: SetForm
    c: Tensor
    index: Tensor
    constraint: ChanceConstraint


def _model_pairs(constraint: ChanceConstraint, source: LearnedModel, roll: Rollout) -> _ModelPairs:
    """Line 4: c⁽ʳ⁾(x, u) (3.7) of every visited pair, one batched form over all visited states."""
    alive = roll.alive  # (T, b)
    flat = roll.states[:-1][alive]  # (N, n) the visited states of D_model
    form = constraint.form(source.belief, source.env.barriers, flat)
    applied = roll.actions[alive]  # (N, m) clipped, as the system would see them
    c = torch.full(alive.shape, torch.inf, dtype=torch.float64)
    c[alive] = constraint.function(form)(applied).detach()
    index = torch.full(alive.shape, -1, dtype=torch.long)
    index[alive] = torch.arange(flat.shape[0])
    return _ModelPairs(form, c, index, constraint)


def _update_pass(
    agent: ActorCritic,
    env: ControlAffineEnv,
    roll: Rollout,
    raw: Tensor,
    pairs: _ModelPairs,
    lam: float,
    penalty: Tensor,
) -> int:
    """Line 5, one pass: for t = 0..T−1 a batched actor-critic step on the rollouts alive at t; adds each
    rollout's penalty to ``penalty`` (b,) and returns the failed c count."""
    c_failed = 0
    T, b = roll.alive.shape
    phi = agent.critic.features(roll.states.reshape(-1, env.n)).view(T + 1, b, -1)  # φ of every state, once
    # numpy views: a step's batch is indexed in a few µs (all rows while every rollout is alive)
    alive, phi_np, states, actions = roll.alive.numpy(), phi.numpy(), roll.states.numpy(), raw.numpy()
    rewards, terminated, c = roll.rewards.numpy(), roll.terminated.numpy(), pairs.c.numpy()
    penalty_np = penalty.numpy()  # a view: adding to it adds to ``penalty``
    for t in range(T):
        mask = alive[t]
        if not mask.any():
            break
        rows = slice(None) if mask.all() else mask
        pathwise = None  # u -> c at the step's states, for the reparameterised penalty
        if agent.reparameterize:
            index = pairs.index[t][torch.from_numpy(mask)]
            fn = pairs.constraint.function(pairs.form.rows(index))
            pathwise = lambda v, fn=fn: fn(env.clip_action(v))  # noqa: E731
        batch = (phi_np[t], phi_np[t + 1], states[t], actions[t], rewards[t], terminated[t], c[t])
        info = agent.update_on_features(  # the rollout's batches are finite by construction (`Rollout.alive`)
            *(torch.from_numpy(a[rows]) for a in batch), lam, constraint=pathwise
        )
        penalty_np[rows] += info.penalty.numpy()
        c_failed += info.n_failed
    return c_failed
