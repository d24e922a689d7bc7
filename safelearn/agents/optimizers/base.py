"""The policy-optimiser interface: the role that improves a policy once per Algorithm-3 iteration (lines 2–5).

An optimiser owns the policy it improves (a `GaussianActor`, or an `AffineActor`: `mean_action`, `sample`,
`state_dict`), its own
randomness and, if it has one, its own Lagrange multiplier. `improve(source, constraint)` draws experience from
a `DataSource` — the true system (Experiment 2) or the learned model (Experiment 3) — and the chance constraint
c⁽ʳ⁾ (3.7) under the source's belief, updates the policy, and returns namespaced metrics (``policy/…``). An
optimiser may also record rows of its inner progress (generations, epochs) in `history` (``iteration`` is the
Algorithm-3 iteration, ``step`` a running index over the run), which the experiment logs.

A new optimiser is one module subclassing `PolicyOptimizer` and one ``conf/optimizer/NAME.yaml`` whose
``_target_`` is its class; the runner builds it with the env and the run's random streams (``env=``,
``streams=``); its ``policy`` argument is a partial of `safelearn.agents.policy.rbf_policy` (or another
builder) that it calls with those two.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

from safelearn.agents.affine import AffineActor
from safelearn.agents.networks import GaussianActor
from safelearn.agents.sources import DataSource
from safelearn.chance import ChanceConstraint
from safelearn.errors import ArgumentError


class PolicyOptimizer(ABC):
    """Improves `policy` from a data source under the chance constraint (module docstring).

    Attributes:
        policy: the Gaussian policy π_θ being improved.
        history: rows of inner progress, oldest first (may stay empty).
    """

    policy: GaussianActor | AffineActor

    def __init__(self, policy: GaussianActor | AffineActor) -> None:
        if not isinstance(policy, GaussianActor | AffineActor):
            raise ArgumentError(
                f"policy must be a GaussianActor or an AffineActor; got {type(policy).__name__}"
            )
        self.policy = policy
        self.history: list[dict[str, float]] = []

    @abstractmethod
    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        """One policy improvement on experience from ``source`` (Algorithm 3, lines 2–5); returns metrics."""

    @property
    def lam(self) -> float | None:
        """The Lagrange multiplier λ of the optimiser's objective (3.11), None if it has none."""
        return None

    def state_dict(self) -> dict[str, Any]:
        """The policy's weights (an optimiser adds its own state)."""
        return {"policy": self.policy.state_dict()}
