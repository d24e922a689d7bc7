"""Upper-confidence-bound action selection, thesis (3.15)-(3.16)."""

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from safelearn.barriers import Barrier, BarrierSet, as_set
from safelearn.chance import ChanceConstraint
from safelearn.errors import ArgumentError
from safelearn.exploration.base import BoxLike, Explorer, Proposal, as_state, make_generator, uniform
from safelearn.models.base import DynamicsModel


class UCBExplorer(Explorer):
    """Optimistic, information-seeking action selection over a finite candidate set.

    For candidates u_j (uniform in the box, plus the 2^m box corners for m <= 6, plus an even grid for
    m = 1) the acquisition (3.15) is

        A(u) = ‖μ(x, u) / s‖ + β ‖σ(x, u) / s‖,

    with μ (n,) the predicted mean of ẋ = F(x)ū, σ_i the square root of the i-th diagonal entry of its
    predictive covariance (both from `model.predict`), and s a per-state-dimension scale. The action is the
    arg max (3.16), i.e. "select then verify". With `restrict_to_admitted` only candidates admitted by the
    chance constraint (3.7), c(x, u) < 0, are scored; if none is admitted the least-violating candidate
    (smallest c) is returned and "ucb/none_admitted" is counted.

    Args:
        model: dynamics model providing predict(x (b,n), u (b,m)) -> (mean (b,n), cov (b,n,n)).
        low: (m,) lower action bounds.
        high: (m,) upper action bounds.
        beta: exploration weight β >= 0 of (3.15).
        n_candidates: number of uniform random candidates per call (>= 1).
        seed: int seed or torch.Generator.
        scale: (n,) positive per-state-dimension scale s (default ones).
        n_grid: grid points for m = 1 (endpoints included; 0 disables the grid).
        restrict_to_admitted: score only admitted candidates (needs barriers and constraint).
        barriers: the control barrier functions of the chance constraint (a BarrierSet or one Barrier).
        constraint: the chance constraint (3.7).
    """

    stat_keys = ("ucb/proposals", "ucb/none_admitted")

    def __init__(
        self,
        model: DynamicsModel,
        low: BoxLike,
        high: BoxLike,
        beta: float = 1.0,
        n_candidates: int = 64,
        seed: int | torch.Generator = 0,
        scale: Sequence[float] | Tensor | None = None,
        n_grid: int = 21,
        restrict_to_admitted: bool = False,
        barriers: Barrier | BarrierSet | None = None,
        constraint: ChanceConstraint | None = None,
    ) -> None:
        super().__init__(low, high)
        if isinstance(beta, bool) or not isinstance(beta, int | float) or not 0 <= beta < math.inf:
            raise ArgumentError(f"beta must be a finite number >= 0; got {beta!r}")
        if isinstance(n_candidates, bool) or not isinstance(n_candidates, int) or n_candidates < 1:
            raise ArgumentError(f"n_candidates must be an int >= 1; got {n_candidates!r}")
        if isinstance(n_grid, bool) or not isinstance(n_grid, int) or n_grid < 0 or n_grid == 1:
            raise ArgumentError(f"n_grid must be 0 or an int >= 2; got {n_grid!r}")
        if getattr(model, "m", self.m) != self.m:
            raise ArgumentError(f"model.m={model.m} does not match the action box of dimension {self.m}")
        self.model = model
        self.beta = float(beta)
        self.n_candidates = n_candidates
        self.n_grid = n_grid
        self.generator = make_generator(seed)
        self.scale = None if scale is None else torch.as_tensor(scale, dtype=torch.float64).reshape(-1)
        if self.scale is not None and not (torch.isfinite(self.scale).all() and (self.scale > 0).all()):
            raise ArgumentError(f"scale must be finite and positive; got {scale!r}")
        self.restrict_to_admitted = bool(restrict_to_admitted)
        if self.restrict_to_admitted and (barriers is None or constraint is None):
            raise ArgumentError(
                f"restrict_to_admitted=True needs barriers and constraint; got {barriers!r}, {constraint!r}"
            )
        self.barriers = None if barriers is None else as_set(barriers)
        self.constraint = constraint
        self._fixed = self._fixed_candidates()

    def _fixed_candidates(self) -> Tensor:
        """Box corners (m <= 6) and, for m = 1, an even grid: (q, m)."""
        parts = []
        if self.m <= 6:
            bits = torch.cartesian_prod(*[torch.tensor([0.0, 1.0], dtype=torch.float64)] * self.m)
            parts.append(self.low + (self.high - self.low) * bits.reshape(-1, self.m))
        if self.m == 1 and self.n_grid:
            grid = torch.linspace(0.0, 1.0, self.n_grid, dtype=torch.float64)[:, None]
            parts.append(self.low + (self.high - self.low) * grid)
        return torch.cat(parts) if parts else torch.empty((0, self.m), dtype=torch.float64)

    def candidates(self) -> Tensor:
        """This call's candidate actions: n_candidates uniform draws, then the fixed ones, (N, m)."""
        return torch.cat([uniform(self.low, self.high, self.n_candidates, self.generator), self._fixed])

    def acquisition(self, x: Tensor, u: Tensor) -> Tensor:
        """A(u) of (3.15) for candidates u (N, m) at one state x (n,): (N,)."""
        xs = x.expand(u.shape[0], -1)
        mean, cov = self.model.predict(xs, u)  # (N, n), (N, n, n)
        sigma = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0.0).sqrt()  # (N, n)
        if self.scale is not None:
            mean, sigma = mean / self.scale, sigma / self.scale
        return torch.linalg.vector_norm(mean, dim=-1) + self.beta * torch.linalg.vector_norm(sigma, dim=-1)

    def propose(self, x: Tensor) -> Proposal:
        """arg max of the acquisition over the candidates, (3.16): x (n,) -> u (m,)."""
        x = as_state(x)
        u = self.candidates()
        score = self.acquisition(x, u)
        score = torch.where(torch.isfinite(score), score, torch.full_like(score, -torch.inf))
        self.stats["ucb/proposals"] += 1
        if self.restrict_to_admitted:
            # one state, broadcast over the candidates; c (N,) of (3.7), +inf where not computable
            c = self.constraint.values(self.model, self.barriers, x.expand(u.shape[0], -1), u)
            admitted = c < 0
            if not admitted.any():
                self.stats["ucb/none_admitted"] += 1
                return Proposal(u[int(torch.argmin(c))].clone())
            score = torch.where(admitted, score, torch.full_like(score, -torch.inf))
        return Proposal(u[int(torch.argmax(score))].clone())
