"""Log marginal likelihood of the matrix variate GP with its hand-derived gradient (DESIGN §2.1).

Rows of Y (k×n) ~ N(0, K ⊗ A), so log p(Y) = log N(vec Y; 0, K ⊗ A) needs only the k×k factor of K and the
n×n factor of A, never the kn×kn covariance; its gradient in (ℓ, B̄, σ², A) is analytic.
"""

import math

import torch
from torch import Tensor

from safelearn.models.kernel import cholesky, gram


class KroneckerLogLikelihood(torch.autograd.Function):
    """log p(Y) = −½[n·log det K + k·log det A + tr(A⁻¹YᵀK⁻¹Y)] − (kn/2)·log 2π, Y (k, n) ~ MN(0, K, A),
    as a function of (ℓ, B̄, σ², A), with analytic gradients (DESIGN §2.1).

    One k×k Cholesky forward and one Cholesky inverse backward; with α = K⁻¹Y, S = YᵀK⁻¹Y,
    K̄ = ∂/∂K = ½(αA⁻¹αᵀ − nK⁻¹) and Q = K̄∘K (the kernel part):
    ∂/∂σ² = tr K̄,  ∂/∂B̄ = Ūᵀ(K̄∘κ)Ū,  ∂/∂ℓ_d = Σ_ij Q_ij (x_id − x_jd)²/ℓ_d³,  ∂/∂A = ½(A⁻¹SA⁻¹ − kA⁻¹).
    X, Ū and Y are data (no gradient).
    """

    @staticmethod
    def forward(
        ctx, ell: Tensor, Bbar: Tensor, noise: Tensor, A: Tensor, X: Tensor, Ubar: Tensor, Y: Tensor
    ) -> Tensor:
        k, n = Y.shape
        K, kappa, ubu = gram(X, Ubar, ell, Bbar, noise)
        L = cholesky(K, "the k×k Gram matrix K")
        L_A = cholesky(A, "A")
        alpha = torch.cholesky_solve(Y, L)  # (k, n)
        S = Y.T @ alpha  # (n, n)
        A_inv = torch.cholesky_inverse(L_A)
        logdet_K = 2.0 * L.diagonal().log().sum()
        logdet_A = 2.0 * L_A.diagonal().log().sum()
        ctx.save_for_backward(L, alpha, A_inv, S, kappa, ubu, X, Ubar, ell)
        return -0.5 * (n * logdet_K + k * logdet_A + (A_inv * S).sum()) - 0.5 * k * n * math.log(2 * math.pi)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, ...]:
        L, alpha, A_inv, S, kappa, ubu, X, Ubar, ell = ctx.saved_tensors
        k, n = alpha.shape
        K_bar = (alpha @ A_inv @ alpha.T).sub_(torch.cholesky_inverse(L), alpha=n).mul_(0.5 * grad)
        grad_noise = K_bar.diagonal().sum()
        K_bar.mul_(kappa)  # now K̄∘κ
        grad_Bbar = Ubar.T @ K_bar @ Ubar
        Q = K_bar.mul_(ubu)  # K̄∘κ∘ŪB̄Ūᵀ, symmetric
        Xs = X / ell
        grad_ell = 2.0 * ((Xs.square() * Q.sum(1, keepdim=True)).sum(0) - (Xs * (Q @ Xs)).sum(0)) / ell
        grad_A = 0.5 * grad * (A_inv @ S @ A_inv - k * A_inv)
        return grad_ell, grad_Bbar, grad_noise, grad_A, None, None, None
