"""Data sources: the true system counts its steps, unsafe states and shield repairs (recounted here from the
trajectories and the filter itself); the model costs nothing, follows ``mode`` and ``starts``. The start states
they hand out are distinct, independent draws: of the system's start box (tested against U(low, high)), or of
the visited states (``starts="branch"``); the true system's policy episodes start from such draws too."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from scipy import stats

from safelearn.agents.optimizers.actor_critic import ActorCriticOptimizer
from safelearn.agents.policy import rbf_policy
from safelearn.agents.sources import LearnedModel, TrueSystem
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.envs.cartpole import CartPoleEnv
from safelearn.exploration.qp_filter import QPFilter
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel
from safelearn.models.rollout import true_rollout
from safelearn.seeding import Streams
from tests.agents.known_cases import AT_THE_LIMIT, Blind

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
    h = env.barriers[0].h(expected.states[1:].reshape(-1, 2)).reshape(alive.shape)
    assert source.steps == int(alive.sum()) and source.steps < 180  # the third start ends at the goal
    assert source.unsafe_visits == int(((h < 0) & alive).sum()) > 0
    source.rollout(push_left, x0[:1], horizon=5)  # a shorter rollout adds its own steps
    assert source.steps == int(alive.sum()) + 5
    source.record(7, 2)
    assert (source.steps, source.unsafe_visits) == (int(alive.sum()) + 12, int(((h < 0) & alive).sum()) + 2)
    assert [source.reset_seed(), source.reset_seed()] == [1, 2] and source.episodes == 2


def test_a_shielded_true_system_applies_and_counts_the_filters_repairs():
    env = PendulumEnv()
    barrier = env.barriers[0].with_gains((0.04, 0.4))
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


def test_the_true_system_counts_the_unsafe_states_reached_not_the_repeated_last_one_nor_h_equal_zero():
    """An episode ended at its first unsafe state counts that state once; a cart at rest on the track limit
    (h = 0, safe) counts none, one beyond it (h = −0.1) one per step."""
    env = MountainCarEnv(integrator="semi_implicit", terminate_unsafe=True)
    source = TrueSystem(env, OracleModel(env), 60, np.random.default_rng(0), reset_seeds=lambda e: e)
    roll = source.rollout(push_left, torch.tensor([[-0.75, -0.02]], dtype=DT))
    assert source.unsafe_visits == 1 and bool(roll.terminated.any()) and source.steps < 60
    cartpole = CartPoleEnv(terminate_unsafe=False)
    at_rest = TrueSystem(cartpole, OracleModel(cartpole), 5, np.random.default_rng(0), lambda e: e)
    at_rest.rollout(lambda x: torch.zeros(len(x), 1, dtype=DT), AT_THE_LIMIT[:1])
    assert (at_rest.steps, at_rest.unsafe_visits) == (5, 0)
    at_rest.rollout(lambda x: torch.zeros(len(x), 1, dtype=DT), AT_THE_LIMIT[1:])
    assert (at_rest.steps, at_rest.unsafe_visits) == (10, 5)


def test_a_shielded_true_system_hands_the_filter_the_box_clipped_action_and_counts_failures_as_fallbacks():
    """u = +20 beyond the box reaches the filter as +7.5, admitted unchanged near the top (+20 itself would be
    'solved', a repair); a filter whose belief fails returns clip(0) and every call counts as a fallback."""
    env = PendulumEnv()
    x0 = torch.tensor([[math.pi, 0.0]], dtype=DT)
    shield = QPFilter(OracleModel(env), env.barriers[0], env.action_low, env.action_high, CONSTRAINT)
    assert shield.filter(x0[0], torch.tensor([20.0], dtype=DT)).status == "solved"
    source = TrueSystem(env, OracleModel(env), 3, np.random.default_rng(0), lambda e: e, shield=shield)
    roll = source.rollout(lambda x: torch.full((len(x), 1), 20.0, dtype=DT), x0)
    assert (source.shield_repairs, source.shield_fallbacks) == (0, 0) and bool((roll.actions == 7.5).all())
    blind = QPFilter(Blind(env), env.barriers[0], env.action_low, env.action_high, CONSTRAINT)
    failing = TrueSystem(env, OracleModel(env), 3, np.random.default_rng(0), lambda e: e, shield=blind)
    roll = failing.rollout(lambda x: torch.full((len(x), 1), 2.0, dtype=DT), x0)
    assert (failing.shield_repairs, failing.shield_fallbacks) == (0, 3) and bool((roll.actions == 0).all())


@pytest.mark.parametrize("kind", ["true system", "model"])
def test_a_rollout_runs_at_most_the_sources_horizon(kind):
    env = MountainCarEnv(integrator="semi_implicit")
    x0 = torch.tensor([[-0.5, 0.0], [-0.6, 0.0]], dtype=DT)
    for asked, steps in ((None, 5), (3, 3), (50, 5)):
        source = source_of(kind, env, np.random.default_rng(0), horizon=5)
        roll = source.rollout(push_left, x0, horizon=asked)
        assert roll.states.shape == (steps + 1, 2, 2), asked
        assert source.steps == (2 * steps if kind == "true system" else 0)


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


# ------------------------------------------------------------------------------------ where rollouts start
SYSTEMS = {
    "pendulum": PendulumEnv,  # a start range in both coordinates
    "mountain car": lambda: MountainCarEnv(start_velocity=(-0.02, 0.02)),
}


def source_of(kind: str, env, rng: np.random.Generator, horizon: int = 10):
    if kind == "true system":
        return TrueSystem(env, OracleModel(env), horizon, rng, reset_seeds=lambda e: e)
    return LearnedModel(env, OracleModel(env), horizon, rng)


def assert_uniform_on_the_start_box(env, x0: torch.Tensor) -> None:
    """Every coordinate of the starts (b, n) is U(start_low, start_high) (Kolmogorov-Smirnov at a fixed seed),
    and the coordinates are drawn independently (no correlation)."""
    for i in range(env.n):
        low, high = float(env.start_low[i]), float(env.start_high[i])
        x = x0[:, i].numpy()
        assert low <= x.min() and x.max() <= high, i
        assert stats.kstest(x, stats.uniform(low, high - low).cdf).pvalue > 1e-3, i
    assert abs(np.corrcoef(x0.T.numpy())[0, 1]) < 3 / math.sqrt(len(x0))


@pytest.mark.parametrize("kind", ["true system", "model"])
@pytest.mark.parametrize("system", list(SYSTEMS))
def test_starts_are_b_distinct_draws_distributed_as_the_systems_start_box(kind, system):
    env = SYSTEMS[system]()
    source = source_of(kind, env, np.random.default_rng(0))
    x0 = source.starts(2000)
    assert x0.shape == (2000, env.n) and x0.dtype == DT
    assert len(torch.unique(x0, dim=0)) == 2000
    assert_uniform_on_the_start_box(env, x0)
    few = source.starts(12)  # a search's starts: each its own draw, and fresh ones on the next call
    assert len(torch.unique(few, dim=0)) == 12 and not (few[:, None] == x0[None]).all(-1).any()
    again = source_of(kind, env, np.random.default_rng(0)).starts(2000)
    torch.testing.assert_close(again, x0, rtol=0, atol=0)  # the source's stream, not a hidden one


def test_branch_starts_are_independent_draws_from_the_visited_states_at_the_time_of_the_call():
    env = MountainCarEnv()
    visited = torch.as_tensor(np.random.default_rng(1).uniform([-1.1, -0.06], [0.4, 0.06], size=(8, 2)))
    data = [visited]
    source = LearnedModel(
        env, OracleModel(env), 10, np.random.default_rng(0), starts="branch", visited=lambda: data[0]
    )
    x0 = source.starts(4000)
    match = (x0[:, None, :] == visited[None]).all(-1)  # (b, k) start j is visited state i
    assert bool((match.sum(1) == 1).all())
    assert stats.chisquare(match.sum(0).numpy()).pvalue > 1e-3  # every visited state alike, ~500 times
    assert not torch.equal(source.starts(4000), x0)
    grown = torch.cat([visited, torch.tensor([[0.1, 0.01], [0.2, -0.01]], dtype=DT)])
    data[0] = grown  # D_true grew: the next starts branch from the new states too
    counts = (source.starts(4000)[:, None, :] == grown[None]).all(-1).sum(0).numpy()
    assert counts.sum() == 4000 and stats.chisquare(counts).pvalue > 1e-3


def test_the_true_systems_policy_episodes_start_from_distinct_states_of_the_start_box():
    """Experiment 2's optimiser resets the system once per episode with the source's reset seed: each episode
    starts from its own draw of the start distribution."""
    env = PendulumEnv()
    starts = []
    reset = env.reset

    def recording(**kwargs):
        obs, info = reset(**kwargs)
        starts.append(obs.copy())
        return obs, info

    env.reset = recording
    streams = Streams(0)
    policy = functools.partial(rbf_policy, low=[0.8, -8.0], high=[5.5, 8.0], n_features=20, samples=50)
    optimizer = ActorCriticOptimizer(env, streams, policy)
    source = TrueSystem(
        env, OracleModel(env), 1, np.random.default_rng(0), lambda e: streams.integer("policy_reset", e)
    )
    for _ in range(60):
        optimizer.improve(source, CONSTRAINT)
    x0 = torch.as_tensor(np.stack(starts))
    assert source.episodes == len(x0) == 60 and source.steps == 60
    assert len(torch.unique(x0, dim=0)) == 60
    assert_uniform_on_the_start_box(env, x0)
