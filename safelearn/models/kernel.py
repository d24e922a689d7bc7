"""The k×k Gram matrix of the matrix variate GP and its Cholesky factor (thesis 2.6).

κ(x, x') = exp(−½(x−x')ᵀΛ⁻¹(x−x')), Λ = diag(ℓ²) (outputscale 1), and for data X (k, n), Ū (k, 1+m)
K = κ(X, X) ∘ (ŪB̄Ūᵀ) + σ²I, i.e. K_ij = κ(x_i, x_j)·ū_iᵀB̄ū_j + σ²δ_ij, factorised as K = LLᵀ.
"""

import torch
from torch import Tensor

from safelearn.models.base import DTYPE


def cholesky(K: Tensor, what: str, max_tries: int = 6) -> Tensor:
    """Lower Cholesky factor of K (…, k, k); on failure add jitter 1e-10..1e-5 × mean diag, then raise."""
    if not torch.isfinite(K).all():
        raise torch.linalg.LinAlgError(f"{what} has non-finite entries; check the data and hyperparameters")
    L, info = torch.linalg.cholesky_ex(K)
    if not info.any():
        return L
    scale = K.diagonal(dim1=-2, dim2=-1).mean().abs().detach().clamp_min(torch.finfo(DTYPE).tiny)
    eye = torch.eye(K.shape[-1], dtype=K.dtype)
    for t in range(max_tries):
        jitter = scale * 10.0 ** (-10 + t)
        L, info = torch.linalg.cholesky_ex(K + jitter * eye)
        if not info.any():
            return L
    raise torch.linalg.LinAlgError(
        f"{what} is not positive definite even with jitter {float(jitter):.3g}; "
        "check the data (duplicates, scale) and the hyperparameters"
    )


def rbf(x1s: Tensor, x2s: Tensor) -> Tensor:
    """κ = exp(−½‖x1s_i − x2s_j‖²) on lengthscale-scaled inputs x/ℓ (the ARD RBFKernel), (q1, q2)."""
    log_k = torch.addmm(-0.5 * x2s.square().sum(1), x1s, x2s.T)
    log_k.sub_(0.5 * x1s.square().sum(1, keepdim=True)).clamp_(max=0.0)
    return log_k.exp_()


def gram(
    X: Tensor, Ubar: Tensor, ell: Tensor, Bbar: Tensor, noise: Tensor | float
) -> tuple[Tensor, Tensor, Tensor]:
    """K = κ(X, X) ∘ (ŪB̄Ūᵀ) + σ²I (k, k), with the factors κ(X, X) and ŪB̄Ūᵀ."""
    kappa = rbf(X / ell, X / ell)
    ubu = Ubar @ Bbar @ Ubar.T
    K = kappa * ubu
    K.diagonal().add_(noise)
    return K, kappa, ubu
