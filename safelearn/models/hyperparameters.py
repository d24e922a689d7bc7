"""Hyperparameters θ = (ℓ, A, B̄, σ²) of the matrix variate GP (thesis 2.6, DESIGN §2.1), and their checks.

ℓ (n,) are the ARD lengthscales of κ, Λ = diag(ℓ²); A (n×n) and B̄ ((1+m)×(1+m)) are WWᵀ + diag(v), v > 0,
with A = tr₀·Ã / tr Ã at a fixed trace tr₀ (identifiability, see `safelearn.models.mvgp`); σ² > 0 is the
noise in units of A. Training maximises log p(Y) + Σ log p(θ) over the registered gpytorch priors.
"""

from collections.abc import Sequence

import gpytorch
import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import IndexKernel, RBFKernel
from gpytorch.priors import Prior
from torch import Tensor

from safelearn.models.base import DTYPE


class Hyperparameters(gpytorch.Module):
    """Learnable hyperparameters: lengthscales ℓ (RBFKernel), A (tr A fixed), B̄ (IndexKernels), noise σ².

    A and B̄ use IndexKernel's full-rank parameterisation WWᵀ + diag(v), v > 0; σ² is a raw parameter
    with a GreaterThan constraint. Priors are registered on the modules and summed by `log_prior`.
    """

    def __init__(
        self,
        n: int,
        m: int,
        lengthscale_prior: Prior | None = None,
        lengthscale_constraint: Interval | None = None,
        noise_prior: Prior | None = None,
        noise_constraint: Interval | None = None,
    ) -> None:
        super().__init__()
        self.kernel = RBFKernel(
            ard_num_dims=n, lengthscale_prior=lengthscale_prior, lengthscale_constraint=lengthscale_constraint
        )
        with torch.random.fork_rng(
            devices=[]
        ):  # IndexKernel draws its (overwritten) init from the global RNG
            self.row = IndexKernel(num_tasks=n, rank=n)
            self.col = IndexKernel(num_tasks=1 + m, rank=1 + m)
        self.register_buffer("a_trace", torch.tensor(float(n)))
        self.register_parameter("raw_noise", torch.nn.Parameter(torch.zeros(())))
        self.register_constraint("raw_noise", noise_constraint or GreaterThan(1e-6))
        if noise_prior is not None:
            self.register_prior("noise_prior", noise_prior, lambda mod: mod.noise)
        self.to(DTYPE)
        self.set(torch.ones(n, dtype=DTYPE), torch.eye(n, dtype=DTYPE), torch.eye(1 + m, dtype=DTYPE), 1e-2)

    @property
    def lengthscale(self) -> Tensor:
        """(n,) ℓ, Λ = diag(ℓ²)."""
        return self.kernel.lengthscale.reshape(-1)

    @property
    def A(self) -> Tensor:
        """(n, n) row covariance, tr A = a_trace."""
        a_tilde = self.row.covar_matrix.to_dense()
        return a_tilde * (self.a_trace / a_tilde.diagonal().sum())

    @property
    def Bbar(self) -> Tensor:
        """((1+m), (1+m)) column covariance of the prior."""
        return self.col.covar_matrix.to_dense()

    @property
    def noise(self) -> Tensor:
        """() σ², the observation noise in units of A."""
        return self.raw_noise_constraint.transform(self.raw_noise)

    def log_prior(self) -> Tensor:
        """Σ log p(θ) over the registered gpytorch priors."""
        total = torch.zeros((), dtype=DTYPE)
        for _, module, prior, closure, _ in self.named_priors():
            total = total + prior.log_prob(closure(module)).sum()
        return total

    @torch.no_grad()
    def set(self, lengthscale: Tensor, A: Tensor, Bbar: Tensor, noise: float | Tensor) -> None:
        """Set validated hyperparameters exactly (A, B̄ symmetric positive definite)."""
        self.kernel.lengthscale = lengthscale.reshape(1, -1)
        self.a_trace.copy_(A.diagonal().sum())
        for index_kernel, mat in ((self.row, A), (self.col, Bbar)):
            delta = 0.5 * torch.linalg.eigvalsh(mat)[0]  # WWᵀ = mat − δI stays positive definite
            index_kernel.covar_factor.copy_(
                torch.linalg.cholesky(mat - delta * torch.eye(len(mat), dtype=DTYPE))
            )
            index_kernel.var = delta * torch.ones(len(mat), dtype=DTYPE)
        self.initialize(
            raw_noise=self.raw_noise_constraint.inverse_transform(torch.as_tensor(noise, dtype=DTYPE))
        )


def _as_matrix(value: Tensor | Sequence, name: str, shape: tuple[int, ...]) -> Tensor:
    """float64 tensor of the given shape with finite entries, else ValueError naming `name`."""
    t = torch.as_tensor(value, dtype=DTYPE)
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}; got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite; got {t}")
    return t


def _as_spd(value: Tensor | Sequence, name: str, size: int) -> Tensor:
    """Symmetric positive definite (size, size) float64 matrix, else ValueError."""
    t = _as_matrix(value, name, (size, size))
    if not torch.allclose(t, t.T, rtol=1e-10, atol=1e-12) or torch.linalg.eigvalsh(t)[0] <= 0:
        raise ValueError(f"{name} must be symmetric positive definite; got {t.tolist()}")
    return 0.5 * (t + t.T)
