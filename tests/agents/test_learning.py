"""Known-answer learning tests of ActorCritic on toy problems (tests of the whole update, not its parts).

The learning rates are higher than the thesis's 4e-5 / 1e-5 (which need ~10⁵ updates on these toys):
actor 5e-3 and critic 3e-2 with batches of 32 transitions for the bandits, critic 1e-3 for the chain (with Adam
the semi-gradient TD iteration has a step-size threshold: at 2e-3 the chain's critic first approaches the
fixed point, then drifts away again as Adam's second-moment estimate decays; at 1e-3 it converges).
"""

from collections.abc import Callable

import pytest
import torch

from safelearn.agents import ActorCritic, GaussianActor, LinearCritic, RBFFeatures

DT = torch.float64
ACTOR_LR, CRITIC_LR, BATCH, UPDATES = 5e-3, 3e-2, 32, 200
GRID = torch.linspace(-0.9, 0.9, 7, dtype=DT)[:, None]  # (7, 1) test states


def _bandit(
    reward: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    constraint: Callable[[torch.Tensor], torch.Tensor] | None = None,
    lam: float = 0.0,
    penalty: str = "literal",
    reparameterize: bool = False,
    penalise_reward: bool = True,
    seed: int = 0,
) -> torch.Tensor:
    """Contextual bandit: x ~ U(−1, 1), one step, terminal; returns μ(x) on GRID (7,).

    c = constraint(u) is passed as the chance constraint of the applied pair (zeros if penalise_reward is
    False) and, with reparameterize, also as the differentiable callable.
    """
    gen = torch.Generator().manual_seed(seed)
    features = RBFFeatures(seed=seed).fit(2 * torch.rand(1000, 1, generator=gen, dtype=DT) - 1)
    actor, critic = GaussianActor(features, seed=seed), LinearCritic(features, seed=seed + 1)
    agent = ActorCritic(actor, critic, ACTOR_LR, CRITIC_LR, penalty=penalty, reparameterize=reparameterize)
    terminal = torch.ones(BATCH, dtype=torch.bool)
    for _ in range(UPDATES):
        x = 2 * torch.rand(BATCH, 1, generator=gen, dtype=DT) - 1  # (b, 1)
        u = actor.sample(x, gen)  # (b, 1)
        c = constraint(u) if constraint is not None and penalise_reward else torch.zeros(BATCH, dtype=DT)
        agent.update(x, u, reward(x, u), x, terminal, c, lam, constraint if reparameterize else None)
    return actor.mean_action(GRID)[:, 0]


def _target(x: torch.Tensor) -> torch.Tensor:
    return 0.5 + 0.3 * x


def test_mean_action_moves_to_the_known_optimum() -> None:
    """r = −(u − u*(x))², u*(x) = 0.5 + 0.3x: the mean action must reach u* (it starts near 0)."""
    mean = _bandit(lambda x, u: -((u - _target(x)) ** 2).sum(-1))
    assert (mean - _target(GRID[:, 0])).abs().max() < 0.1


# λ moves actions: r = −(u − 1)² prefers u = 1; c(x, u) = u − 0.2 admits u < 0.2.
def _prefer_one(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    return -((u - 1.0) ** 2).sum(-1)


def _c(u: torch.Tensor) -> torch.Tensor:
    return u[:, 0] - 0.2


def test_without_lambda_the_mean_goes_to_one() -> None:
    assert (_bandit(_prefer_one, _c, lam=0.0) - 1.0).abs().max() < 0.1


def test_literal_penalty_known_optimum() -> None:
    """E[−(u − 1)² − λ(u − 0.2)] over N(μ, σ²) is maximal at μ = 1 − λ/2 for any σ: 0.5 for λ = 1."""
    assert (_bandit(_prefer_one, _c, lam=1.0) - 0.5).abs().max() < 0.1


def test_hinge_penalty_moves_to_the_admitted_boundary() -> None:
    """With λ = 4 the hinge optimum max E[−(u − 1)² − 4·max(u − 0.2, 0)] is just below u = 0.2."""
    mean = _bandit(_prefer_one, _c, lam=4.0, penalty="hinge")
    assert (mean < 0.35).all() and (mean > 0.0).all()


def test_reparameterised_penalty_known_optimum() -> None:
    """Pathwise gradient of the penalty: the same optimum 1 − λ/2 as the score-function estimate (the
    immediate penalty is counted once, not twice: that would give 1 − λ = 0)."""
    mean = _bandit(_prefer_one, _c, lam=1.0, reparameterize=True)
    assert abs(mean.mean() - 0.5) < 0.1 and (mean - 0.5).abs().max() < 0.25


def test_pathwise_gradient_alone_moves_the_mean() -> None:
    """c = 0 for the reward, so only the pathwise term λ·∂c/∂u can move μ away from 1, to 1 − λ/2."""
    mean = _bandit(_prefer_one, _c, lam=1.0, reparameterize=True, penalise_reward=False)
    assert abs(mean.mean() - 0.5) < 0.1 and (mean - 0.5).abs().max() < 0.25


@pytest.mark.parametrize("penalty", ["literal", "hinge"])
def test_critic_learns_the_penalised_return(penalty: str) -> None:
    """A 5-state chain s_0 → ... → s_4 (terminal) with fixed r_i and c_i: v(s_i) → Σ_j γ^(j−i)(r_j − λ·pen(c_j))."""
    gamma, lam = 0.9, 0.5
    s = torch.linspace(0, 1, 5, dtype=DT)[:, None]  # (5, 1)
    x_next = torch.cat([s[1:], s[-1:]])  # s_4's successor is irrelevant (terminal)
    terminal = torch.tensor([False, False, False, False, True])
    r = torch.tensor([1.0, -0.5, 2.0, 0.0, 3.0], dtype=DT)
    c = torch.tensor([0.2, -0.4, 0.6, -0.1, 0.3], dtype=DT)
    surrogate = r - lam * (c if penalty == "literal" else c.clamp(min=0))
    value = torch.zeros(5, dtype=DT)
    for i in reversed(range(5)):
        value[i] = surrogate[i] + (gamma * value[i + 1] if i < 4 else 0.0)
    gen = torch.Generator().manual_seed(1)
    features = RBFFeatures(seed=0).fit(torch.rand(1000, 1, generator=gen, dtype=DT))
    agent = ActorCritic(
        GaussianActor(features), LinearCritic(features), 1e-5, 1e-3, gamma=gamma, penalty=penalty
    )
    for _ in range(800):  # converges geometrically: max error ~1e-4 after 800 updates, ~1e-8 after 1100
        agent.update(s, agent.actor.sample(s, gen), r, x_next, terminal, c, lam)
    assert torch.allclose(agent.critic(s).detach(), value, rtol=0, atol=1e-3)
