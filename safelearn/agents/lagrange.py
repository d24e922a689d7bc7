"""The Lagrange multiplier λ of the safety-constrained objective (3.11)-(3.13): fixed, or adapted.

    fixed:  λ = lam
    auto:   λ ← max(0, λ + lr·(violation_rate − budget))        (projected dual ascent)

Dual ascent on the measured violation rate is how Lagrangian safe-RL methods set the multiplier (e.g. the
PID/Lagrangian baselines of Safety Gym and OmniSafe): λ grows while the policy violates more often than the
budget allows and shrinks back to 0 when it is safely inside, so nobody has to guess the scale of λ in the
units of c (DESIGN §3.1 Fact 4). The caller decides what a violation is (e.g. a rejected pair, c ≥ 0, or an
unsafe visit) and over what window the rate is measured.
"""

from __future__ import annotations

import math
from numbers import Real

from safelearn.errors import ArgumentError


def _check(name: str, value: float, low: float, high: float = math.inf, low_open: bool = False) -> float:
    ok = isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > low if low_open else value >= low) and value <= high
    if not ok:
        interval = f"{'(' if low_open else '['}{low}, {high}{']' if math.isfinite(high) else ')'}"
        raise ArgumentError(f"{name} must be a finite number in {interval}; got {value!r}")
    return float(value)


class LagrangeMultiplier:
    """λ >= 0, fixed or updated by projected dual ascent.

    Args:
        lam: a number >= 0 for a fixed λ, or "auto" for dual ascent.
        lr: dual-ascent step size (> 0), used when lam = "auto".
        budget: allowed violation rate in [0, 1], used when lam = "auto".
        init: the starting λ (>= 0) when lam = "auto".
    """

    def __init__(
        self, lam: float | str = 0.0, lr: float = 0.1, budget: float = 0.0, init: float = 0.0
    ) -> None:
        self.auto = lam == "auto"
        self.lr = _check("lr", lr, 0.0, low_open=True)
        self.budget = _check("budget", budget, 0.0, 1.0)
        self._value = _check("init", init, 0.0) if self.auto else _check("lam (or 'auto')", lam, 0.0)

    @property
    def value(self) -> float:
        """The current λ."""
        return self._value

    def update(self, violation_rate: float) -> float:
        """One dual-ascent step on the measured violation rate in [0, 1] (no change when fixed); returns λ."""
        rate = _check("violation_rate", violation_rate, 0.0, 1.0)
        if self.auto:
            self._value = max(0.0, self._value + self.lr * (rate - self.budget))
        return self._value

    def __repr__(self) -> str:
        if self.auto:
            return f"LagrangeMultiplier(auto, value={self._value}, lr={self.lr}, budget={self.budget})"
        return f"LagrangeMultiplier(fixed, value={self._value})"
