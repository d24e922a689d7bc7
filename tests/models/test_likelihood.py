"""KroneckerLogLikelihood: analytic gradients against autograd through the dense density."""

import torch

from safelearn.models.likelihood import KroneckerLogLikelihood

DT = torch.float64


def spd(size: int, gen: torch.Generator) -> torch.Tensor:
    w = torch.randn(size, size, dtype=DT, generator=gen)
    return w @ w.T / size + 0.3 * torch.eye(size, dtype=DT)


def rbf(x1: torch.Tensor, x2: torch.Tensor, ell: torch.Tensor) -> torch.Tensor:
    d = (x1[:, None, :] - x2[None, :, :]) / ell
    return torch.exp(-0.5 * d.square().sum(-1))


def test_likelihood_gradients_match_autograd_of_dense_density():
    """Analytic gradients of KroneckerLogLikelihood = autograd through the dense N(vec Y; 0, K ⊗ A)."""
    n, m, k = 2, 2, 7
    gen = torch.Generator().manual_seed(3)
    X = torch.randn(k, n, dtype=DT, generator=gen)
    Ubar = torch.cat([torch.ones(k, 1, dtype=DT), torch.randn(k, m, dtype=DT, generator=gen)], dim=1)
    Y = torch.randn(k, n, dtype=DT, generator=gen)
    theta = [torch.tensor([0.7, 1.3], dtype=DT), spd(1 + m, gen), torch.tensor(0.2, dtype=DT), spd(n, gen)]
    grads = []
    for dense in (False, True):
        ell, Bbar, noise, A = (t.clone().requires_grad_() for t in theta)
        if dense:
            K = rbf(X, X, ell) * (Ubar @ Bbar @ Ubar.T) + noise * torch.eye(k, dtype=DT)
            value = torch.distributions.MultivariateNormal(torch.zeros(k * n, dtype=DT), torch.kron(K, A))
            value = value.log_prob(Y.reshape(-1))
        else:
            value = KroneckerLogLikelihood.apply(ell, Bbar, noise, A, X, Ubar, Y)
        grads.append(torch.autograd.grad(value, (ell, Bbar, noise, A)))
    for analytic, reference in zip(*grads, strict=True):
        torch.testing.assert_close(analytic, reference, rtol=1e-9, atol=1e-10)
