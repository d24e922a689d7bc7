"""Evaluation of a policy on the true system, plain and behind the CBF-QP filter (safelearn.agents.episodes)."""

from __future__ import annotations

import math

import numpy as np
import torch

from safelearn.agents.episodes import evaluate_policy
from safelearn.agents.features import RBFFeatures
from safelearn.agents.networks import GaussianActor
from safelearn.envs import PendulumEnv
from safelearn.exploration.qp_filter import QPFilter
from safelearn.models import OracleModel

STARTS = torch.tensor([[math.pi, 0.0], [math.pi - 0.3, 0.0], [math.pi + 0.3, -0.3]], dtype=torch.float64)


def pushing_actor(torque: float) -> GaussianActor:
    """A policy whose mean action is the constant ``torque`` (negative: toward the unsafe sector)."""
    states = np.random.default_rng(0).uniform([0.0, -8.0], [6.3, 8.0], size=(200, 2))
    actor = GaussianActor(RBFFeatures(n_components=40, seed=0).fit(states), 1, seed=0)
    with torch.no_grad():
        actor.mean_head.weight.zero_()
        actor.mean_head.bias.fill_(torque)
    return actor


def shield(env: PendulumEnv, k_alpha: tuple[float, float] | None) -> QPFilter:
    barrier = env.barrier if k_alpha is None else env.barrier.with_gains(k_alpha)
    return QPFilter(OracleModel(env), barrier, env.action_low, env.action_high, p=0.95, zeta=0.1)


def test_the_shield_keeps_a_policy_that_drives_into_the_sector_safe_with_gains_the_torque_can_follow():
    env = PendulumEnv()
    actor = pushing_actor(-7.5)
    plain = evaluate_policy(env, actor, STARTS, 200)
    assert (plain.unsafe_visits > 0).all() and not plain.shielded
    assert "eval/shield_repairs" not in plain.metrics()
    slow = evaluate_policy(env, actor, STARTS, 200, shield(env, (0.04, 0.4)))  # poles at -0.2 s⁻¹
    assert (slow.unsafe_visits == 0).all() and (slow.min_h > 0).all()
    assert slow.shield_repairs > 0 and slow.metrics()["eval/shield_repairs"] == slow.shield_repairs
    # the pendulum's own gains (poles at -2 s⁻¹) brake too late for |u| <= 7.5 against gravity: even with the
    # exact model the filter falls back and the pendulum enters the sector
    fast = evaluate_policy(env, actor, STARTS, 200, shield(env, None))
    assert (fast.unsafe_visits > 0).all() and fast.shield_fallbacks > 0


def test_an_unshielded_evaluation_applies_the_clipped_mean_action():
    env = PendulumEnv()
    actor = pushing_actor(-20.0)  # beyond the box: the system sees -7.5
    roll = evaluate_policy(env, actor, STARTS[:1], 5).rollout
    assert torch.all(roll.actions[roll.alive] == -7.5)
