"""Hyperparameters θ = (ℓ, A, B̄, σ²) of the matrix variate GP (thesis 2.6, DESIGN §2.1), in units of the data.

ℓ (n,) are the ARD lengthscales of κ, Λ = diag(ℓ²); A (n×n) and B̄ ((1+m)×(1+m)) are symmetric positive
definite; σ² > 0 is the noise in units of A. The raw parameters live in standardised units, set from the
training data by `standardise`:

    ℓ' = ℓ / s_x,   A' = A / (s_y s_yᵀ),   B̄' = B̄ ∘ (s_u s_uᵀ)

with s_x the spread (standard deviation) of each state coordinate, s_y the RMS of each target coordinate and
s_u the RMS of each coordinate of ū, so that every raw parameter is O(1) whatever the system's units (which
is what makes a quasi-Newton method converge in few iterations). A' and B̄' are WWᵀ + diag(v), v > 0
(gpytorch IndexKernels); ℓ' is the lengthscale of a gpytorch RBFKernel.

Identifiability: (B̄, σ², A) → (B̄/c, σ²/c, cA) leaves K ⊗ A and hence the model unchanged, so the kernel's
outputscale is 1 and tr B̄' is held fixed. `standardise` rescales it to 1: then tr B̄' ≈ mean_i ū_iᵀB̄ū_i (exact
when ū has uncorrelated coordinates) is the data's signal variance in units of A and σ² is the ratio of noise
to signal variance. That ratio is where the noise floor (the lower bound of the noise constraint) and any noise
prior act, and the lengthscale prior acts on ℓ' = ℓ / s_x: both mean the same on every system.

The noise floor (NOISE_FLOOR = 1e-6, `MatrixVariateGP(noise_floor=...)`) is a regulariser, not a measured
noise: the finite differences are exact, so the MAP σ² sits on it, and it trades the safe pairs admitted
against caution. On Experiment 1 (ζ = 0.1, p = 0.95, seeds 0-4) the shares of safe pairs admitted by the
next-state / oracle label were 65.0 / 98.4 % at 1e-5, 65.2 / 98.7 % at 1e-6 and 65.5 / 99.1 % at 1e-7 (the
200-step Adam fit it replaces: 65.2 / 98.7 %), with no unsafe pair admitted and no calibration violation at
any of them; on the pendulum explorer comparison 1e-5 admitted fewer oracle-safe pairs than the Adam fit with
UCB, 1e-6 more with every explorer. 1e-6 is the most cautious of these that gives up nothing against the fit
it replaces, and keeps K's condition number below ~k·10⁶ (the posterior variance near the data, ~σ², keeps
its digits; at 1e-12 it loses them all on 300 points).
"""

import math
from collections.abc import Sequence

import gpytorch
import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import IndexKernel, RBFKernel
from gpytorch.priors import LogNormalPrior, Prior
from torch import Tensor

from safelearn.errors import ArgumentError
from safelearn.models.base import DTYPE

NOISE_FLOOR = 1e-6  # default lower bound of σ², the noise-to-signal variance ratio (`MatrixVariateGP`)
NOISE_START = 1e-2  # σ² from which training restarts when the data ask for more noise than the floor
_AT_FLOOR = 1e-6  # σ² <= floor·(1 + this) counts as on the floor
_ON_FLOOR = 1e-9  # σ² on the floor is stored as floor·(1 + this) (the constraint's transform is open there)


LENGTHSCALE_PRIOR = (2.0, 1.5)  # median and log-scale of the default LogNormal prior on ℓ/s_x


def default_lengthscale_prior() -> LogNormalPrior:
    """The default prior on ℓ' = ℓ/s_x (lengthscales in units of the spread of the training states):
    log ℓ' ~ N(log 2, 1.5²), broad (95% between 0.1 and 38 spreads) so that the data decide wherever they
    inform ℓ, and the MAP problem has a finite optimum also in a coordinate they do not."""
    median, scale = LENGTHSCALE_PRIOR
    return LogNormalPrior(torch.tensor(math.log(median), dtype=DTYPE), torch.tensor(scale, dtype=DTYPE))


class Hyperparameters(gpytorch.Module):
    """Learnable hyperparameters in standardised units (module docstring): ℓ' (RBFKernel), A' and B̄'
    (IndexKernels, tr B̄' fixed), σ² (a raw parameter with a gpytorch constraint), and the units as buffers.

    Priors are registered on the gpytorch modules and summed by `log_prior`; they see ℓ' and σ².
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
        self.register_buffer("x_scale", torch.ones(n))
        self.register_buffer("y_scale", torch.ones(n))
        self.register_buffer("u_scale", torch.ones(1 + m))
        self.register_buffer("b_trace", torch.tensor(1.0))
        self.register_parameter("raw_noise", torch.nn.Parameter(torch.zeros(())))
        self.register_constraint("raw_noise", noise_constraint or GreaterThan(NOISE_FLOOR))
        if noise_prior is not None:
            self.register_prior("noise_prior", noise_prior, lambda mod: mod.noise)
        self.to(DTYPE)
        self.set(torch.ones(n, dtype=DTYPE), torch.eye(n, dtype=DTYPE), torch.eye(1 + m, dtype=DTYPE), 1e-2)

    # ------------------------------------------------------------------------------------ real-unit values
    @property
    def lengthscale(self) -> Tensor:
        """(n,) ℓ, Λ = diag(ℓ²)."""
        return self.kernel.lengthscale.reshape(-1) * self.x_scale

    @property
    def A(self) -> Tensor:
        """(n, n) row covariance."""
        return self.row.covar_matrix.to_dense() * (self.y_scale[:, None] * self.y_scale[None, :])

    @property
    def Bbar(self) -> Tensor:
        """((1+m), (1+m)) column covariance of the prior."""
        b_tilde = self.col.covar_matrix.to_dense()
        b_std = b_tilde * (self.b_trace / b_tilde.diagonal().sum())  # B̄', tr B̄' = b_trace
        return b_std / self._u_outer()

    @property
    def noise(self) -> Tensor:
        """() σ², the observation noise in units of A (the noise-to-signal ratio after `standardise`)."""
        return self.raw_noise_constraint.transform(self.raw_noise)

    @property
    def noise_floor(self) -> float:
        """The lower bound of σ² (the noise constraint's)."""
        return float(self.raw_noise_constraint.lower_bound)

    def noise_at_floor(self) -> bool:
        """Whether σ² sits on a positive floor (to within a relative 1e-6)."""
        floor = self.noise_floor
        return floor > 0 and float(self.noise.detach()) <= floor * (1 + _AT_FLOOR)

    def log_prior(self) -> Tensor:
        """Σ log p(θ) over the registered gpytorch priors."""
        total = torch.zeros((), dtype=DTYPE)
        for _, module, prior, closure, _ in self.named_priors():
            total = total + prior.log_prob(closure(module)).sum()
        return total

    # ------------------------------------------------------------------------------------------- setting
    @torch.no_grad()
    def set(self, lengthscale: Tensor, A: Tensor, Bbar: Tensor, noise: float | Tensor) -> None:
        """Set validated real-unit hyperparameters exactly, under the current units (A, B̄ symmetric positive
        definite); tr B̄' becomes whatever B̄ gives."""
        self.kernel.lengthscale = (lengthscale / self.x_scale).reshape(1, -1)
        B_std = Bbar * self._u_outer()
        self.b_trace.copy_(B_std.diagonal().sum())
        A_std = A / (self.y_scale[:, None] * self.y_scale[None, :])
        for index_kernel, mat in ((self.row, A_std), (self.col, B_std)):
            delta = 0.5 * torch.linalg.eigvalsh(mat)[0]  # WWᵀ = mat − δI stays positive definite
            index_kernel.covar_factor.copy_(
                torch.linalg.cholesky(mat - delta * torch.eye(len(mat), dtype=DTYPE))
            )
            index_kernel.var = delta * torch.ones(len(mat), dtype=DTYPE)
        self.initialize(
            raw_noise=self.raw_noise_constraint.inverse_transform(torch.as_tensor(noise, dtype=DTYPE))
        )

    @torch.no_grad()
    def standardise(self, X: Tensor, Ubar: Tensor, Y: Tensor) -> None:
        """Take the units of the training data X (k, n), Ū (k, 1+m), Y (k, n) and re-express the current
        hyperparameters in them with tr B̄' = 1 (the same model: (B̄, σ², A) → (B̄/c, σ²/c, cA)). σ² on the
        floor stays on it; one that the rescaling takes below the floor is raised to it."""
        ell, A, Bbar, noise = self.lengthscale, self.A, self.Bbar, float(self.noise)
        on_floor = self.noise_at_floor()
        self._take_units(X, Ubar, Y)
        c = float((Bbar * self._u_outer()).diagonal().sum())
        keep = not on_floor and noise / c > self.noise_floor * (1 + _AT_FLOOR)
        self.set(ell, A * c, Bbar / c, noise / c if keep else self.floor_value())

    @torch.no_grad()
    def initialise(self, X: Tensor, Ubar: Tensor, Y: Tensor) -> None:
        """Data-based starting values in the units of the data X (k, n), Ū (k, 1+m), Y (k, n): ℓ' = 2 (twice
        the spread of X, the median of the default lengthscale prior; from ℓ' = 1 L-BFGS ended in a worse local
        optimum on 500 pendulum transitions), A' = Y'ᵀY'/k (+ 1e-3 of its mean diagonal), B̄' = I/(1+m), σ² on
        the floor (the data here are noise-free finite differences; `training` restarts from σ² = NOISE_START
        when they are not)."""
        k, n = Y.shape
        self._take_units(X, Ubar, Y)
        Y_std = Y / self.y_scale
        A_std = Y_std.T @ Y_std / k
        A_std = A_std + (1e-3 * A_std.diagonal().mean() + 1e-8) * torch.eye(n, dtype=DTYPE)
        c = Ubar.shape[1]
        Bbar = torch.eye(c, dtype=DTYPE) / (c * self._u_outer())
        A = A_std * self.y_scale[:, None] * self.y_scale[None, :]
        self.set(LENGTHSCALE_PRIOR[0] * self.x_scale, A, Bbar, self.floor_value())

    def _take_units(self, X: Tensor, Ubar: Tensor, Y: Tensor) -> None:
        """s_x = std of X, s_y = RMS of Y, s_u = RMS of Ū per coordinate (1 where that is 0 or undefined)."""
        self.x_scale.copy_(_scale(X.std(0) if X.shape[0] > 1 else torch.ones_like(X[0])))
        self.y_scale.copy_(_scale(Y.square().mean(0).sqrt()))
        self.u_scale.copy_(_scale(Ubar.square().mean(0).sqrt()))

    def _u_outer(self) -> Tensor:
        return self.u_scale[:, None] * self.u_scale[None, :]

    def floor_value(self) -> float:
        """The value σ² takes on a positive floor (else NOISE_START)."""
        floor = self.noise_floor
        return floor * (1 + _ON_FLOOR) if floor > 0 else NOISE_START


def _scale(s: Tensor) -> Tensor:
    """Positive per-coordinate scales: non-positive or non-finite ones become 1."""
    return torch.where(torch.isfinite(s) & (s > 0), s, torch.ones_like(s))


def _as_matrix(value: Tensor | Sequence, name: str, shape: tuple[int, ...]) -> Tensor:
    """float64 tensor of the given shape with finite entries, else ArgumentError naming `name`."""
    t = torch.as_tensor(value, dtype=DTYPE)
    if tuple(t.shape) != shape:
        raise ArgumentError(f"{name} must have shape {shape}; got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ArgumentError(f"{name} must be finite; got {t}")
    return t


def _as_spd(value: Tensor | Sequence, name: str, size: int) -> Tensor:
    """Symmetric positive definite (size, size) float64 matrix, else ArgumentError."""
    t = _as_matrix(value, name, (size, size))
    if not torch.allclose(t, t.T, rtol=1e-10, atol=1e-12) or torch.linalg.eigvalsh(t)[0] <= 0:
        raise ArgumentError(f"{name} must be symmetric positive definite; got {t.tolist()}")
    return 0.5 * (t + t.T)
