"""The dynamics-model interface shared by the matrix variate GP and the oracle.

A model describes the control-affine dynamics ẋ = F(x)ū, F(x) = [f(x) g(x)] ∈ R^{n×(1+m)}, ū = [1; u],
by a matrix normal belief vec F(x) ~ N(vec M(x), B(x, x) ⊗ A) (thesis (2.34)-(2.36)). All tensors are
float64 and batched: states (b, n), actions (b, m).
"""

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import NamedTuple, Self

import torch
from torch import Tensor

from safelearn.errors import ArgumentError

DTYPE = torch.float64


class Posterior(NamedTuple):
    """Matrix normal belief over F at a batch of states, thesis (2.36).

    Attributes:
        M: (b, n, 1+m) mean of F(x).
        B: (b, 1+m, 1+m) column covariance B_k(x, x); Cov(vec F(x)) = B ⊗ A.
        A: (n, n) row covariance.
    """

    M: Tensor
    B: Tensor
    A: Tensor


class Jet(NamedTuple):
    """Posterior moments and their state derivatives needed by the CBC of relative degree 2 (DESIGN §2.3).

    With β(y, z) = e0ᵀ B_k(y, z) e0 and every derivative taken at y = z = x:

    Attributes:
        M: (b, n, 1+m) posterior mean M_k(x).
        B: (b, 1+m, 1+m) B_k(x, x).
        A: (n, n) row covariance.
        J: (b, n, n) J[i, d] = ∂(M_k(x) e0)_i / ∂x_d, the drift-mean Jacobian (prior mean included).
        g: (b, n) ∂β(y, z)/∂y.
        beta12: (b, n, n) ∂²β(y, z)/∂y ∂zᵀ.
        G: (b, n, 1+m) G[d, j] = ∂/∂y_d [e0ᵀ B_k(y, x) e_j].
    """

    M: Tensor
    B: Tensor
    A: Tensor
    J: Tensor
    g: Tensor
    beta12: Tensor
    G: Tensor


class DynamicsModel(ABC):
    """A belief over the control-affine dynamics F(x) = [f(x) g(x)].

    Attributes:
        n: state dimension.
        m: action dimension.
    """

    n: int
    m: int

    @abstractmethod
    def fit(self, X: Tensor, U: Tensor, Xdot: Tensor) -> Self:
        """Condition on (and, if learnable, train from) transitions ẋ_i = F(x_i)ū_i + noise.

        Args:
            X: (k, n) states.
            U: (k, m) actions.
            Xdot: (k, n) state derivatives (finite differences, thesis 3.5).

        Returns:
            self.
        """

    num_dropped: int = 0  # transitions of the last data given that a capped model did not keep

    @property
    def num_points(self) -> int:
        """Number of transitions the belief is conditioned on (none for a model that does not learn)."""
        return 0

    def condition(self, X: Tensor, U: Tensor, Xdot: Tensor) -> Self:
        """Condition on transitions at the current hyperparameters, without training (default: `fit`)."""
        return self.fit(X, U, Xdot)

    @abstractmethod
    def posterior(self, x: Tensor) -> Posterior:
        """Belief over F at states x of shape (b, n)."""

    def mean(self, x: Tensor) -> Tensor:
        """The posterior mean M_k(x) alone, (b, n, 1+m) for states (b, n) (what a mean-model rollout needs;
        a model may compute it without the covariance)."""
        return self.posterior(x).M

    @abstractmethod
    def cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        """Column cross-covariance B_k(x1_i, x2_j), shape (q1, q2, 1+m, 1+m), for x1 (q1, n), x2 (q2, n)."""

    @abstractmethod
    def jet(self, x: Tensor) -> Jet:
        """Posterior moments and derivatives at states x of shape (b, n) (DESIGN §2.3)."""

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Belief over ẋ = F(x)ū, thesis (2.36).

        Args:
            x: (b, n) states.
            u: (b, m) actions.

        Returns:
            mean M ū of shape (b, n) and covariance (ūᵀ B ū) A of shape (b, n, n).
        """
        post = self.posterior(x)
        ubar = _ubar(u, self.m)  # (b, 1+m)
        mean = (post.M @ ubar.unsqueeze(-1)).squeeze(-1)
        scale = (ubar.unsqueeze(-2) @ post.B @ ubar.unsqueeze(-1)).squeeze(-1).squeeze(-1)  # (b,)
        return mean, scale[:, None, None] * post.A


def _ubar(u: Tensor, m: int) -> Tensor:
    """ū = [1; u] row-wise: (b, m) -> (b, 1+m), float64."""
    u = torch.as_tensor(u, dtype=DTYPE)
    if u.ndim != 2 or u.shape[1] != m:
        raise ArgumentError(f"u must have shape (batch, {m}); got {tuple(u.shape)}")
    return torch.cat([torch.ones_like(u[:, :1]), u], dim=1)


def check_transitions(X: Tensor, U: Tensor, Xdot: Tensor, n: int, m: int) -> tuple[Tensor, Tensor, Tensor]:
    """float64 (k, n), (k, m), (k, n) finite transitions with k >= 1, else ArgumentError naming the argument."""
    arrays = []
    for name, value, width in (("X", X, n), ("U", U, m), ("Xdot", Xdot, n)):
        if value is None:
            raise ArgumentError(f"{name} is required")
        t = torch.as_tensor(value, dtype=DTYPE)
        if t.ndim != 2 or t.shape[1] != width:
            raise ArgumentError(f"{name} must have shape (k, {width}); got {tuple(t.shape)}")
        if t.shape[0] == 0:
            raise ArgumentError(f"{name} is empty: at least one transition is needed")
        if not torch.isfinite(t).all():
            raise ArgumentError(
                f"{name} must be finite; it has {int((~torch.isfinite(t)).sum())} non-finite entries"
            )
        arrays.append(t)
    if len({t.shape[0] for t in arrays}) != 1:
        raise ArgumentError(
            f"X, U, Xdot must have the same number of rows; got {[t.shape[0] for t in arrays]}"
        )
    return arrays[0], arrays[1], arrays[2]


def check_states(x: Tensor, n: int, name: str) -> Tensor:
    """float64 (b, n) states (non-finite entries propagate to NaN moments, which callers reject)."""
    t = torch.as_tensor(x, dtype=DTYPE)
    if t.ndim != 2 or t.shape[1] != n:
        raise ArgumentError(f"{name} must have shape (batch, {n}); got {tuple(t.shape)}")
    return t


def drift_jacobian(drift: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """Jacobian ∂f(x)_i/∂x_d of a batched, torch-differentiable drift, row by row.

    The rows of a dynamics function are independent, so the Jacobian of the batch sum Σ_b f(x_b) with respect
    to x holds every per-state Jacobian (torch.func.jacrev, one vectorised backward pass per output).

    Args:
        drift: callable (b, n) -> (b, n).
        x: (b, n) states.

    Returns:
        (b, n, n) Jacobians, J[b, i, d] = ∂f(x_b)_i / ∂x_{b,d}.
    """
    if x.shape[0] == 0:
        return x.new_zeros(0, x.shape[1], x.shape[1])
    jac = torch.func.jacrev(lambda z: drift(z).sum(0))(x)  # (n, b, n)
    return jac.permute(1, 0, 2).contiguous()
