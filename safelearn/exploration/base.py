"""The explorer interface: one method, propose(x) -> Proposal(u, status) (DESIGN §1, thesis 3.4.1).

An explorer turns the current state into the action to try on the true system and says what happened to it:
status "proposed" is a candidate the loop still has to verify (Algorithm 3); a safety filter returns an action
already repaired by the CBF-QP (Algorithm 4) with the QP's outcome as the status ("unchanged", "solved",
"fallback", "failed", `safelearn.exploration.qp_filter`).
"""

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from safelearn.errors import ArgumentError

BoxLike = float | Sequence[float] | np.ndarray | Tensor
PROPOSED = "proposed"


class Proposal(NamedTuple):
    """An explorer's action at one state and what happened to it.

    Attributes:
        u: (m,) float64 action inside the box.
        status: "proposed" (to be verified, Algorithm 3) or a filter's outcome (Algorithm 4).
    """

    u: Tensor
    status: str = PROPOSED

    @property
    def filtered(self) -> bool:
        """The action comes from a safety filter (Algorithm 4), not a bare proposal (Algorithm 3)."""
        return self.status != PROPOSED


class Explorer(ABC):
    """Base class of every exploration strategy.

    Attributes:
        low: (m,) float64 lower action bounds.
        high: (m,) float64 upper action bounds.
        m: action dimension.
        stats: namespaced counters (e.g. "qp/solves"); reset by `reset_stats`.
    """

    stat_keys: tuple[str, ...] = ()

    def __init__(self, low: BoxLike, high: BoxLike) -> None:
        self.low, self.high = as_box(low, high)
        self.m = int(self.low.numel())
        self.stats: dict[str, int] = {}
        self.reset_stats()

    @abstractmethod
    def propose(self, x: Tensor) -> Proposal:
        """Action to try at state x (n,) float64, with its status: a `Proposal` ((m,) action inside the box)."""

    def reset(self) -> None:  # noqa: B027 - an optional hook, a no-op unless an explorer keeps episode state
        """Forget per-episode state (e.g. a held random action); counters and random streams are kept."""

    def reset_stats(self) -> None:
        """Set every counter in `stats` to zero."""
        self.stats = dict.fromkeys(self.stat_keys, 0)


def as_box(low: BoxLike, high: BoxLike) -> tuple[Tensor, Tensor]:
    """Validate an action box and return it as two (m,) float64 tensors.

    Args:
        low: lower bounds, a scalar or a length-m sequence.
        high: upper bounds, same shape as `low`.

    Returns:
        (low, high), each (m,) float64 with low < high, all finite.
    """
    lo = torch.as_tensor(np.asarray(low, dtype=np.float64) if not isinstance(low, Tensor) else low)
    hi = torch.as_tensor(np.asarray(high, dtype=np.float64) if not isinstance(high, Tensor) else high)
    lo = lo.detach().to(torch.float64).reshape(-1).clone()
    hi = hi.detach().to(torch.float64).reshape(-1).clone()
    if lo.numel() == 0 or lo.shape != hi.shape:
        raise ArgumentError(
            f"low and high must be non-empty with the same length; got low={low!r}, high={high!r}"
        )
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise ArgumentError(f"low and high must be finite; got low={low!r}, high={high!r}")
    if not (lo < hi).all():
        raise ArgumentError(
            f"low must be strictly below high in every dimension; got low={low!r}, high={high!r}"
        )
    return lo, hi


def as_state(x: Tensor | np.ndarray) -> Tensor:
    """Validate a single state: a 1-D tensor or array (a gymnasium observation), returned as a float64 tensor.

    Args:
        x: (n,) state.

    Returns:
        (n,) float64 tensor.
    """
    if isinstance(x, np.ndarray):
        x = torch.as_tensor(x)
    if not isinstance(x, Tensor) or x.ndim != 1:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ArgumentError(f"x must be a 1-D tensor or array of shape (n,); got {shape}")
    return x.to(torch.float64)


def increment(stats: dict[str, int], key: str) -> None:
    """Add one to the namespaced counter `key` of `stats` (an explorer's `stats` or a caller's dict)."""
    stats[key] = stats.get(key, 0) + 1


def make_generator(seed: int | torch.Generator) -> torch.Generator:
    """A torch.Generator from a seed (or the generator itself), the only source of randomness of an explorer."""
    if isinstance(seed, torch.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ArgumentError(f"seed must be an int or a torch.Generator; got {seed!r}")
    return torch.Generator().manual_seed(int(seed))


def uniform(low: Tensor, high: Tensor, count: int, generator: torch.Generator) -> Tensor:
    """`count` actions drawn uniformly from the box [low, high]: (count, m) float64."""
    unit = torch.rand((count, low.numel()), generator=generator, dtype=torch.float64)
    return low + (high - low) * unit
