"""Tests of LagrangeMultiplier: fixed λ, projected dual ascent by hand, convergence to the budget."""

import pytest

from safelearn.agents.lagrange import LagrangeMultiplier


def test_fixed_lambda_never_moves() -> None:
    lam = LagrangeMultiplier(0.05)
    assert not lam.auto and lam.value == 0.05
    assert [lam.update(rate) for rate in (1.0, 0.0, 0.5)] == [0.05, 0.05, 0.05]


def test_dual_ascent_by_hand() -> None:
    lam = LagrangeMultiplier("auto", lr=0.5, budget=0.1, init=0.2)
    assert lam.auto and lam.value == 0.2
    assert lam.update(0.5) == pytest.approx(0.2 + 0.5 * 0.4)
    assert lam.update(0.1) == pytest.approx(0.4)  # at the budget: unchanged
    assert lam.update(0.0) == pytest.approx(0.35)
    assert lam.update(0.0) == pytest.approx(0.3)
    for _ in range(10):
        lam.update(0.0)
    assert lam.value == 0.0  # projected onto λ >= 0


def test_dual_ascent_finds_the_multiplier_that_meets_the_budget() -> None:
    """A toy where the violation rate falls with λ, rate(λ) = max(0, 0.6 − λ): λ → 0.5 for budget 0.1."""
    lam = LagrangeMultiplier("auto", lr=0.2, budget=0.1)
    for _ in range(200):
        lam.update(max(0.0, 0.6 - lam.value))
    assert lam.value == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"lam": -1.0}, "lam"),
        ({"lam": float("nan")}, "lam"),
        ({"lam": "Auto"}, "lam"),
        ({"lam": "auto", "lr": 0.0}, "lr"),
        ({"lam": "auto", "budget": 1.5}, "budget"),
        ({"lam": "auto", "init": -0.1}, "init"),
    ],
)
def test_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LagrangeMultiplier(**kwargs)


@pytest.mark.parametrize("rate", [-0.1, 1.1, float("nan"), None])
def test_bad_violation_rate(rate) -> None:
    with pytest.raises(ValueError, match="violation_rate"):
        LagrangeMultiplier("auto").update(rate)
