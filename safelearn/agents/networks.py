"""The actor and critic networks of the thesis (Tables 4.1 and 4.2) on frozen RBF features.

    actor:   μ(x) = W_μ φ(x) + b_μ,   σ(x) = softplus(W_σ φ(x) + b_σ) + min_std,   π(u|x) = N(μ(x), diag σ(x)²)
    critic:  v(x) = wᵀφ(x) + b

φ is a fitted :class:`~safelearn.agents.features.RBFFeatures` (400 features); it is shared, frozen and not a
parameter of either network. Table 4.1 calls the second head a "variance layer"; it is read here as the
standard deviation σ (the common reading of this recipe, e.g. torch.distributions.Normal(mean, softplus(·))),
with the floor min_std = 1e-5 of the table kept a parameter.

Actions are not squashed: π is an unbounded Gaussian and the environment clips a sampled action to its box.
log π(u|x) in the policy gradient (2.49) is that of the unclipped sample u, so the caller passes the sampled,
not the applied, action to the update.

Everything is float64 (states in, actions and values out, and the weights), so the networks interoperate with
the float64 GP and safety code without casts. Weights are initialised like torch.nn.Linear's default
(U(−1/√fan_in, 1/√fan_in)) but from an explicit seed.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.distributions import Normal

from safelearn.agents.features import DTYPE, RBFFeatures
from safelearn.errors import ArgumentError


def _linear(n_in: int, n_out: int, generator: torch.Generator) -> nn.Linear:
    """nn.Linear(n_in, n_out) in float64 with torch's default init drawn from `generator`."""
    layer = nn.Linear(n_in, n_out, dtype=DTYPE)
    bound = 1.0 / math.sqrt(n_in)
    with torch.no_grad():
        nn.init.uniform_(layer.weight, -bound, bound, generator=generator)
        nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
    return layer


def _check_features(features: RBFFeatures) -> RBFFeatures:
    if not isinstance(features, RBFFeatures) or not features.fitted:
        raise ArgumentError(f"features must be a fitted RBFFeatures; got {features!r}")
    return features


class GaussianActor(nn.Module):
    """Gaussian policy π(u|x) = N(μ(x), diag σ(x)²), Table 4.1: linear mean head, softplus std head.

    Args:
        features: the fitted, frozen feature map φ.
        m: action dimension.
        min_std: floor of σ, σ = softplus(·) + min_std (Table 4.1: 1e-5), > 0.
        seed: seeds the weight initialisation.
    """

    def __init__(self, features: RBFFeatures, m: int = 1, min_std: float = 1e-5, seed: int = 0) -> None:
        super().__init__()
        self.features = _check_features(features)
        if isinstance(m, bool) or not isinstance(m, int) or m < 1:
            raise ArgumentError(f"m must be an int >= 1; got {m!r}")
        if not (math.isfinite(min_std) and min_std > 0):
            raise ArgumentError(f"min_std must be a finite number > 0; got {min_std!r}")
        self.m = m
        self.min_std = float(min_std)
        generator = torch.Generator().manual_seed(seed)
        self.mean_head = _linear(features.n_components, m, generator)
        self.std_head = _linear(features.n_components, m, generator)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """μ(x), σ(x): (b, n) -> (b, m), (b, m)."""
        return self.heads(self.features(x))

    def heads(self, phi: Tensor) -> tuple[Tensor, Tensor]:
        """μ, σ from the features φ(x) (b, n_components) (so a caller can share φ with the critic)."""
        return self.mean_head(phi), nn.functional.softplus(self.std_head(phi)) + self.min_std

    def distribution(self, x: Tensor, phi: Tensor | None = None) -> Normal:
        """π(·|x) as a Normal with batch shape (b, m), independent over m: log π(u|x) = log_prob(u).sum(-1).
        ``phi`` = φ(x) if the caller has it already."""
        mean, std = self.heads(self.features(x) if phi is None else phi)
        return Normal(mean, std, validate_args=False)  # σ >= min_std > 0 by construction

    def sample(self, x: Tensor, generator: torch.Generator) -> Tensor:
        """u = μ(x) + σ(x)·ε, ε ~ N(0, I) from `generator`: (b, n) -> (b, m), no gradient, not clipped."""
        with torch.no_grad():
            mean, std = self(x)
            eps = torch.randn(mean.shape, generator=generator, dtype=DTYPE)
            return mean + std * eps

    def mean_action(self, x: Tensor) -> Tensor:
        """The deterministic action μ(x): (b, n) -> (b, m), no gradient."""
        with torch.no_grad():
            return self(x)[0]

    # ---- the search interface (`CMAPolicySearch`): the mean head's weights θ = [vec W_μ, b_μ] --------------
    def theta(self) -> Tensor:
        """θ = [vec W_μ, b_μ] of the mean head: (m(D+1),) float64."""
        return torch.cat([self.mean_head.weight.detach().reshape(-1), self.mean_head.bias.detach()]).clone()

    def set_theta(self, theta: Tensor) -> None:
        """Write θ into the mean head."""
        head, m = self.mean_head, self.m
        with torch.no_grad():
            head.weight.copy_(theta[: theta.numel() - m].reshape(head.weight.shape))
            head.bias.copy_(theta[theta.numel() - m :])

    def population_mean(self, thetas: Tensor, x: Tensor, candidate: Tensor) -> Tensor:
        """The mean of candidate θ_{c(i)} at x_i: thetas (P, d), x (b, n), candidate (b,) -> (b, m)."""
        P, m = thetas.shape[0], self.m
        W = thetas[:, : thetas.shape[1] - m].reshape(P, m, -1)  # (P, m, D)
        bias = thetas[:, thetas.shape[1] - m :]  # (P, m)
        return torch.einsum("ad,amd->am", self.features(x), W[candidate]) + bias[candidate]

    def initialise(self, model: object) -> dict[str, float]:
        """The thesis's actor starts from its seeded weights, whatever the model."""
        return {}


class LinearCritic(nn.Module):
    """State-value function v(x) = wᵀφ(x) + b, Table 4.2.

    Args:
        features: the fitted, frozen feature map φ.
        seed: seeds the weight initialisation.
    """

    def __init__(self, features: RBFFeatures, seed: int = 0) -> None:
        super().__init__()
        self.features = _check_features(features)
        self.value_head = _linear(features.n_components, 1, torch.Generator().manual_seed(seed))

    def forward(self, x: Tensor) -> Tensor:
        """v(x): (b, n) -> (b,)."""
        return self.value(self.features(x))

    def value(self, phi: Tensor) -> Tensor:
        """v from the features φ(x) (b, n_components) -> (b,)."""
        return self.value_head(phi).squeeze(-1)
