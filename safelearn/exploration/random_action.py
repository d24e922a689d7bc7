"""Random action selection (thesis 3.4.1, "Random selection"; Algorithm 3)."""

import torch
from torch import Tensor

from safelearn.errors import ArgumentError
from safelearn.exploration.base import BoxLike, Explorer, Proposal, as_state, make_generator, uniform


class RandomExplorer(Explorer):
    """Uniform random actions in the box, optionally held for several consecutive steps.

    u ~ U([low, high]); with `hold = H` the same draw is returned for H consecutive calls before a new
    one is drawn (DESIGN §4: holding ~20 steps lets Mountain Car reach the left wall). `reset()` drops the
    held action, so the next call draws afresh.

    Args:
        low: (m,) lower action bounds.
        high: (m,) upper action bounds.
        seed: int seed or torch.Generator; the same seed gives the same action sequence.
        hold: number of consecutive calls that share one draw (>= 1).
    """

    stat_keys = ("random/proposals", "random/draws")

    def __init__(self, low: BoxLike, high: BoxLike, seed: int | torch.Generator = 0, hold: int = 1) -> None:
        super().__init__(low, high)
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 1:
            raise ArgumentError(f"hold must be an int >= 1; got {hold!r}")
        self.hold = hold
        self.generator = make_generator(seed)
        self._held: Tensor | None = None
        self._left = 0

    def propose(self, x: Tensor) -> Proposal:
        """A uniform random action (the held one while the hold lasts): x (n,) -> u (m,)."""
        as_state(x)
        if self._held is None or self._left == 0:
            self._held = uniform(self.low, self.high, 1, self.generator)[0]
            self._left = self.hold
            self.stats["random/draws"] += 1
        self._left -= 1
        self.stats["random/proposals"] += 1
        return Proposal(self._held.clone())

    def reset(self) -> None:
        """Drop the held action; the next call draws a new one."""
        self._held = None
        self._left = 0
