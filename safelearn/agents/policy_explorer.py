"""Exploration with the current policy (π_exp = π_θ, beyond the thesis's random π_exp of Algorithm 3).

Model-based learners usually gather data where their policy goes (PILCO, MBPO); here each proposal is a sample
of the current Gaussian policy, clipped to the action box, and the loop still verifies it (Algorithm 3) or the
QP filter repairs it (Algorithm 4, with this explorer as the filter's base). The actor is read at every call,
so the proposals follow the policy as it learns.
"""

import torch
from torch import Tensor

from safelearn.agents.networks import GaussianActor
from safelearn.errors import ArgumentError
from safelearn.exploration.base import BoxLike, Explorer, Proposal, as_state, make_generator


class PolicyExplorer(Explorer):
    """u ~ π_θ(x), clipped to [low, high].

    Args:
        actor: the policy whose samples are proposed.
        low: (m,) lower action bounds.
        high: (m,) upper action bounds.
        seed: int seed or torch.Generator of the sampling noise.
    """

    stat_keys = ("policy/proposals",)

    def __init__(
        self, actor: GaussianActor, low: BoxLike, high: BoxLike, seed: int | torch.Generator = 0
    ) -> None:
        super().__init__(low, high)
        if not isinstance(actor, GaussianActor):
            raise ArgumentError(f"actor must be a GaussianActor; got {actor!r}")
        self.actor = actor
        self.generator = make_generator(seed)

    def propose(self, x: Tensor) -> Proposal:
        """A sample of the policy at x: (n,) -> (m,)."""
        x = as_state(x)
        u = self.actor.sample(x[None], self.generator)[0]
        self.stats["policy/proposals"] += 1
        return Proposal(torch.clamp(u, self.low, self.high))
