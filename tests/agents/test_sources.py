"""Data sources: the true system counts its steps, unsafe states and shield repairs (recounted here from the
trajectories and the filter itself); the model costs nothing, follows ``mode`` and ``starts``."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safelearn.agents.sources import LearnedModel, TrueSystem
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.exploration.qp_filter import QPFilter
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel
from safelearn.models.rollout import true_rollout

DT = torch.float64
CONSTRAINT = ChanceConstraint(0.95, 0.1)


def push_left(x: torch.Tensor) -> torch.Tensor:
    return -torch.ones(x.shape[0], 1, dtype=DT)


def test_the_true_system_counts_every_step_and_every_unsafe_state():
    env = MountainCarEnv(integrator="semi_implicit")
    source = TrueSystem(env, OracleModel(env), 60, np.random.default_rng(0), reset_seeds=lambda e: e)
    x0 = torch.tensor([[-0.5, 0.0], [-0.75, -0.02], [0.44, 0.01]], dtype=DT)
    roll = source.rollout(push_left, x0)
    expected = true_rollout(env, push_left, x0, 60)
    torch.testing.assert_close(roll.states, expected.states)
    alive = expected.alive
    h = env.barrier.h(expected.states[1:].reshape(-1, 2)).reshape(alive.shape)
    assert source.steps == int(alive.sum()) and source.steps < 180  # the third start ends at the goal
    assert source.unsafe_visits == int(((h < 0) & alive).sum()) > 0
    source.rollout(push_left, x0[:1], horizon=5)  # a shorter rollout adds its own steps
    assert source.steps == int(alive.sum()) + 5
    source.record(7, 2)
    assert (source.steps, source.unsafe_visits) == (int(alive.sum()) + 12, int(((h < 0) & alive).sum()) + 2)
    assert [source.reset_seed(), source.reset_seed()] == [1, 2] and source.episodes == 2


def test_a_shielded_true_system_applies_and_counts_the_filters_repairs():
    env = PendulumEnv()
    barrier = env.barrier.with_gains((0.04, 0.4))
    shield = QPFilter(OracleModel(env), barrier, env.action_low, env.action_high, CONSTRAINT)
    source = TrueSystem(env, OracleModel(env), 200, np.random.default_rng(0), lambda e: e, shield=shield)
    x0 = torch.tensor([[math.pi - 0.3, 0.0], [math.pi, 0.0]], dtype=DT)  # pushed towards the unsafe sector
    roll = source.rollout(lambda x: -7.5 * torch.ones(x.shape[0], 1, dtype=DT), x0)
    statuses = [shield.filter(x, torch.tensor([-7.5], dtype=DT)).status for x in roll.states[:-1][roll.alive]]
    assert source.shield_repairs == statuses.count("solved") > 0
    assert source.shield_fallbacks == statuses.count("fallback") + statuses.count("failed")
    assert source.unsafe_visits == 0  # the shield kept it out where the unshielded push enters the sector
    unshielded = TrueSystem(env, OracleModel(env), 200, np.random.default_rng(0), lambda e: e)
    unshielded.rollout(lambda x: -7.5 * torch.ones(x.shape[0], 1, dtype=DT), x0)
    assert unshielded.unsafe_visits > 0


def _gp(env) -> MatrixVariateGP:
    gen = torch.Generator().manual_seed(0)
    X = torch.tensor([-1.0, -0.05], dtype=DT) + torch.tensor([1.4, 0.1], dtype=DT) * torch.rand(
        60, 2, generator=gen, dtype=DT
    )
    U = 2 * torch.rand(60, 1, generator=gen, dtype=DT) - 1
    return MatrixVariateGP(2, 1, iterations=10).fit(X, U, env.xdot(X, U))


def test_the_model_costs_nothing_and_its_rollout_mode_reaches_the_rollouts():
    env = MountainCarEnv()
    gp = _gp(env)
    x0 = torch.tensor([[-0.5, 0.0], [-0.6, 0.01]], dtype=DT)
    mean = LearnedModel(env, gp, 30, np.random.default_rng(0))
    sample = LearnedModel(
        env, gp, 30, np.random.default_rng(0), mode="sample", generator=torch.Generator().manual_seed(1)
    )
    a, b = mean.rollout(push_left, x0), sample.rollout(push_left, x0)
    assert mean.steps == sample.steps == 0 and mean.unsafe_visits == 0
    assert not torch.allclose(a.states, b.states)  # draws of F, not the mean
    again = LearnedModel(env, gp, 30, np.random.default_rng(0)).rollout(push_left, x0)
    torch.testing.assert_close(a.states, again.states)
    oracle = LearnedModel(env, OracleModel(env), 30, np.random.default_rng(0)).rollout(push_left, x0)
    torch.testing.assert_close(oracle.states, true_rollout(env, push_left, x0, 30).states)


def test_model_starts_come_from_the_start_distribution_or_the_visited_states():
    env = MountainCarEnv()
    initial = LearnedModel(env, OracleModel(env), 10, np.random.default_rng(0)).starts(50)
    assert bool(((initial[:, 0] >= -0.6) & (initial[:, 0] <= -0.4) & (initial[:, 1] == 0)).all())
    visited = torch.tensor([[-1.0, 0.05], [-0.9, -0.04]], dtype=DT)
    branch = LearnedModel(
        env, OracleModel(env), 10, np.random.default_rng(0), starts="branch", visited=lambda: visited
    )
    drawn = branch.starts(20)
    assert all(any(torch.equal(row, v) for v in visited) for row in drawn)
    with pytest.raises(ValueError, match="branch"):
        LearnedModel(env, OracleModel(env), 10, np.random.default_rng(0), starts="branch")
    with pytest.raises(ValueError, match="sample"):
        LearnedModel(env, OracleModel(env), 10, np.random.default_rng(0), mode="sample")
