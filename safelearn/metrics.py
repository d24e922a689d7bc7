"""Metrics of safe exploration: the admit/reject confusion of thesis figure 4.5, and calibration.

A state–action pair is *admitted* when the chance constraint holds, c⁽ʳ⁾(x, u) < 0 (3.7), and *safe* by a label:
either the true next state is safe, h(x') ≥ 0 (figure 4.5), or the oracle label, the true CBC⁽ʳ⁾(x, u) > ζ, which
is what the constraint actually claims (3.4).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from safelearn.chance import ChanceConstraint
from safelearn.errors import ArgumentError

CLASSES = ("reject_safe", "reject_unsafe", "admit_unsafe", "admit_safe")


class Confusion(NamedTuple):
    """Counts of the four outcomes of figure 4.5."""

    reject_safe: int
    reject_unsafe: int
    admit_unsafe: int
    admit_safe: int

    @classmethod
    def of(cls, admit: Tensor, safe: Tensor) -> Confusion:
        """Count outcomes from boolean tensors ``admit`` (b,) and ``safe`` (b,)."""
        if admit.shape != safe.shape:
            raise ArgumentError(
                f"admit {tuple(admit.shape)} and safe {tuple(safe.shape)} must have the same shape"
            )
        admit, safe = admit.bool(), safe.bool()
        return cls(
            reject_safe=int((~admit & safe).sum()),
            reject_unsafe=int((~admit & ~safe).sum()),
            admit_unsafe=int((admit & ~safe).sum()),
            admit_safe=int((admit & safe).sum()),
        )

    @property
    def total(self) -> int:
        return sum(self)

    @property
    def n_safe(self) -> int:
        return self.reject_safe + self.admit_safe

    @property
    def n_unsafe(self) -> int:
        return self.reject_unsafe + self.admit_unsafe

    def percent_of_all(self) -> dict[str, float]:
        """Each outcome as a percentage of all pairs (tables 4.3 and 4.4)."""
        total = max(self.total, 1)
        return {k: 100.0 * v / total for k, v in self._asdict().items()}

    def per_class(self) -> dict[str, float]:
        """Each outcome as a share of its class, safe or unsafe (figure 4.6); NaN for an empty class."""

        def ratio(num: int, den: int) -> float:
            return num / den if den else float("nan")

        return {
            "reject_safe": ratio(self.reject_safe, self.n_safe),
            "admit_safe": ratio(self.admit_safe, self.n_safe),
            "reject_unsafe": ratio(self.reject_unsafe, self.n_unsafe),
            "admit_unsafe": ratio(self.admit_unsafe, self.n_unsafe),
        }


class Calibration(NamedTuple):
    """Over the admitted pairs: how often the true CBC⁽ʳ⁾ ≤ ζ, against the allowed rate 1 − p of the constraint."""

    n_admitted: int
    n_violations: int
    rate: float
    allowed: float

    @classmethod
    def of(cls, admit: Tensor, cbc_true: Tensor, constraint: ChanceConstraint) -> Calibration:
        admitted = admit.bool()
        n = int(admitted.sum())
        violations = int((cbc_true[admitted] <= constraint.zeta).sum()) if n else 0
        return cls(n, violations, violations / n if n else float("nan"), 1.0 - constraint.p)


def namespaced(prefix: str, values: dict[str, float]) -> dict[str, float]:
    """``{"a": 1} -> {"prefix/a": 1}`` (metric names are namespaced: ``explore/admit_unsafe``)."""
    return {f"{prefix}/{k}": float(v) for k, v in values.items()}


def model_error(mean: Tensor, truth: Tensor) -> float:
    """Root-mean-square error of the posterior mean of vec F against the true vec F."""
    return float(torch.sqrt(torch.mean((mean - truth) ** 2)))
