"""Oracle dynamics model: the true F(x) = [f(x) g(x)] of an environment with zero uncertainty.

It answers the same questions as the GP — B = 0, A = I, J = ∂f/∂x, g = 0, beta12 = 0, G = 0 — so the
safety computations on it reduce to the exact CBC (DESIGN §2.4) and it labels pairs by their true CBC.
"""

from typing import Protocol, Self

import torch
from torch import Tensor

from safelearn.errors import ArgumentError
from safelearn.models.base import DTYPE, DynamicsModel, Jet, Posterior, check_states, drift_jacobian


class _HasDynamics(Protocol):
    n: int
    m: int

    def drift(self, x: Tensor) -> Tensor: ...  # (b, n) -> (b, n)

    def gain(self, x: Tensor) -> Tensor: ...  # (b, n) -> (b, n, m)


class OracleModel(DynamicsModel):
    """The true dynamics of `env` (anything with n, m and batched, torch-differentiable drift and gain).

    Args:
        env: e.g. a `safelearn.envs.ControlAffineEnv`.
    """

    def __init__(self, env: _HasDynamics) -> None:
        for name in ("drift", "gain"):
            if not callable(getattr(env, name, None)):
                raise ArgumentError(f"env must have a callable {name}(x); got {env!r}")
        self.env = env
        self.n, self.m = int(env.n), int(env.m)

    def fit(self, X: Tensor, U: Tensor, Xdot: Tensor) -> Self:
        """No-op: the oracle already knows F."""
        return self

    def posterior(self, x: Tensor) -> Posterior:
        """M = [f(x) g(x)] (b, n, 1+m), B = 0 (b, 1+m, 1+m), A = I (n, n)."""
        x = check_states(x, self.n, "x")
        return Posterior(
            self._dynamics(x), self._zeros(x.shape[0], 1 + self.m), torch.eye(self.n, dtype=DTYPE)
        )

    def cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        """Zero, (q1, q2, 1+m, 1+m)."""
        x1, x2 = check_states(x1, self.n, "x1"), check_states(x2, self.n, "x2")
        return torch.zeros(x1.shape[0], x2.shape[0], 1 + self.m, 1 + self.m, dtype=DTYPE)

    def jet(self, x: Tensor) -> Jet:
        """True M, J = ∂f/∂x (torch.func.jacrev), and zero for every covariance term."""
        x = check_states(x, self.n, "x")
        b, n, c = x.shape[0], self.n, 1 + self.m
        with torch.enable_grad():
            J = drift_jacobian(lambda z: self.env.drift(z).to(DTYPE), x).detach()
        return Jet(
            M=self._dynamics(x),
            B=self._zeros(b, c),
            A=torch.eye(n, dtype=DTYPE),
            J=J,
            g=torch.zeros(b, n, dtype=DTYPE),
            beta12=self._zeros(b, n),
            G=torch.zeros(b, n, c, dtype=DTYPE),
        )

    def _dynamics(self, x: Tensor) -> Tensor:
        """[f(x) g(x)], (b, n, 1+m)."""
        with torch.no_grad():
            F = torch.cat([self.env.drift(x).unsqueeze(-1), self.env.gain(x)], dim=-1).to(DTYPE)
        expected = (x.shape[0], self.n, 1 + self.m)
        if tuple(F.shape) != expected:
            raise ArgumentError(f"env drift/gain give F of shape {tuple(F.shape)}; expected {expected}")
        return F

    @staticmethod
    def _zeros(b: int, size: int) -> Tensor:
        return torch.zeros(b, size, size, dtype=DTYPE)
