"""Tests of the Gaussian actor (Table 4.1) and the linear critic (Table 4.2)."""

import math

import pytest
import torch
from scipy.stats import kstest, uniform

from safelearn.agents.features import RBFFeatures
from safelearn.agents.networks import GaussianActor, LinearCritic

DT = torch.float64


@pytest.fixture(scope="module")
def features() -> RBFFeatures:
    gen = torch.Generator().manual_seed(0)
    return RBFFeatures().fit(torch.rand(1000, 2, generator=gen, dtype=DT))


def _x(b: int, seed: int = 1) -> torch.Tensor:
    return torch.rand(b, 2, generator=torch.Generator().manual_seed(seed), dtype=DT)


def test_shapes_dtypes_and_parameters(features: RBFFeatures) -> None:
    actor, critic = GaussianActor(features, m=3), LinearCritic(features)
    mean, std = actor(_x(5))
    assert mean.shape == std.shape == (5, 3) and mean.dtype == std.dtype == DT
    assert critic(_x(5)).shape == (5,) and critic(_x(5)).dtype == DT
    # Table 4.1/4.2: two 400 -> m heads and one 400 -> 1 layer; the frozen features are no parameters.
    assert sum(p.numel() for p in actor.parameters()) == 2 * (400 * 3 + 3)
    assert sum(p.numel() for p in critic.parameters()) == 400 + 1
    assert set(actor.state_dict()) == {
        "mean_head.weight",
        "mean_head.bias",
        "std_head.weight",
        "std_head.bias",
    }


def test_heads_are_linear_and_softplus(features: RBFFeatures) -> None:
    actor = GaussianActor(features, m=2, min_std=1e-3)
    x = _x(4)
    phi = features(x)
    mean, std = actor(x)
    W_mu, b_mu = actor.mean_head.weight, actor.mean_head.bias
    W_s, b_s = actor.std_head.weight, actor.std_head.bias
    assert torch.allclose(mean, phi @ W_mu.T + b_mu, atol=1e-14)
    assert torch.allclose(std, torch.log1p(torch.exp(phi @ W_s.T + b_s)) + 1e-3, atol=1e-14)
    critic = LinearCritic(features)
    assert torch.allclose(critic(x), phi @ critic.value_head.weight[0] + critic.value_head.bias, atol=1e-14)


def test_std_floor(features: RBFFeatures) -> None:
    actor = GaussianActor(features, m=1, min_std=1e-5)
    with torch.no_grad():
        actor.std_head.bias.fill_(-1e3)  # softplus -> 0
    assert torch.allclose(actor(_x(3))[1], torch.full((3, 1), 1e-5, dtype=DT), rtol=0, atol=1e-18)


def test_log_prob_is_independent_gaussian(features: RBFFeatures) -> None:
    actor = GaussianActor(features, m=2)
    x = _x(6)
    u = torch.randn(6, 2, generator=torch.Generator().manual_seed(2), dtype=DT)
    mean, std = actor(x)
    expected = (-0.5 * ((u - mean) / std) ** 2 - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    assert torch.allclose(actor.distribution(x).log_prob(u).sum(-1), expected, atol=1e-12)


def test_sample_matches_distribution(features: RBFFeatures) -> None:
    """Monte Carlo: samples at one state have mean μ(x) and standard deviation σ(x) (not the variance)."""
    actor = GaussianActor(features, m=1)
    with torch.no_grad():
        actor.std_head.bias.fill_(1.0)  # σ ≈ 1.3, far from σ² ≈ 1.7
    x = _x(1).expand(40_000, 2)
    u = actor.sample(x, torch.Generator().manual_seed(3))
    mean, std = actor(_x(1))
    assert not u.requires_grad
    assert abs(u.mean() - mean[0, 0]) < 4 * std[0, 0] / 200
    assert abs(u.std() / std[0, 0] - 1) < 0.02


def test_sampling_is_reproducible(features: RBFFeatures) -> None:
    actor = GaussianActor(features, m=2)
    a = actor.sample(_x(5), torch.Generator().manual_seed(4))
    b = actor.sample(_x(5), torch.Generator().manual_seed(4))
    c = actor.sample(_x(5), torch.Generator().manual_seed(5))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert torch.equal(actor.mean_action(_x(5)), actor(_x(5))[0].detach())
    assert not actor.mean_action(_x(5)).requires_grad


def test_initialisation_from_seed(features: RBFFeatures) -> None:
    a, b, c = (GaussianActor(features, seed=s) for s in (0, 0, 1))
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))
    assert not torch.equal(a.mean_head.weight, c.mean_head.weight)
    assert torch.equal(
        LinearCritic(features, seed=3).value_head.weight, LinearCritic(features, seed=3).value_head.weight
    )
    bound = 1 / math.sqrt(400)
    assert a.mean_head.weight.abs().max() <= bound


def test_bad_arguments(features: RBFFeatures) -> None:
    with pytest.raises(ValueError, match="fitted RBFFeatures"):
        GaussianActor(RBFFeatures())
    with pytest.raises(ValueError, match="fitted RBFFeatures"):
        LinearCritic("features")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="m must be"):
        GaussianActor(features, m=0)
    with pytest.raises(ValueError, match="min_std"):
        GaussianActor(features, min_std=0.0)
    with pytest.raises(ValueError, match="shape"):
        GaussianActor(features)(torch.zeros(3, dtype=DT))


def test_weights_start_uniform_within_torch_default_bound(features: RBFFeatures) -> None:
    """Every head starts like torch.nn.Linear: U(−1/√fan_in, 1/√fan_in), fan_in = 400 (Kolmogorov-Smirnov)."""
    actor, critic = GaussianActor(features, m=3, seed=0), LinearCritic(features, seed=0)
    bound = 1 / math.sqrt(400)
    for weight in (actor.mean_head.weight, actor.std_head.weight, critic.value_head.weight):
        sample = weight.detach().reshape(-1).numpy()
        assert kstest(sample, uniform(loc=-bound, scale=2 * bound).cdf).pvalue > 1e-3


def test_default_std_floor_is_table_4_1(features: RBFFeatures) -> None:
    """Table 4.1: σ = Softplus(·) + 1e-5."""
    actor = GaussianActor(features)
    with torch.no_grad():
        actor.std_head.bias.fill_(-1e3)  # softplus -> 0
    assert actor.min_std == 1e-5
    assert torch.allclose(actor(_x(3))[1], torch.full((3, 1), 1e-5, dtype=DT), rtol=0, atol=1e-18)
