"""The safe-exploration phase of Algorithms 3 and 4."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest
import torch

from safelearn.envs import ENVS
from safelearn.exploration.base import Explorer
from safelearn.exploration.random_action import RandomExplorer
from safelearn.loop import explore_episode
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel


@pytest.fixture
def car():
    return ENVS["mountain_car"]()


def test_algorithm3_with_the_oracle_gathers_exact_data_and_stays_safe(car):
    explorer = RandomExplorer(car.action_low, car.action_high, seed=1, hold=5)
    data, stats = explore_episode(
        car, OracleModel(car), explorer, p=0.95, zeta=0.1, horizon=300, seed=0, x0=np.array([-0.7, -0.03])
    )
    assert stats.attempts == 300 and stats.applied + stats.rejected == 300
    assert stats.rejected > 0  # heading left near x1 = -0.8 some random actions must be refused
    assert stats.unsafe_visits == 0
    assert len(data) == stats.applied - stats.clipped
    ubar = torch.cat([torch.ones(len(data), 1, dtype=torch.float64), data.U], dim=1)
    assert torch.allclose(data.Xdot, (car.dynamics(data.X) @ ubar[..., None])[..., 0], atol=1e-12)


def test_a_rejected_action_is_never_applied(car):
    untrained = MatrixVariateGP(car.n, car.m)  # prior only: far too uncertain to admit anything
    explorer = RandomExplorer(car.action_low, car.action_high, seed=0)
    x0 = np.array([-0.5, 0.0])
    data, stats = explore_episode(car, untrained, explorer, p=0.95, zeta=0.1, horizon=20, seed=0, x0=x0)
    assert (stats.applied, stats.rejected, len(data)) == (0, 20, 0)
    np.testing.assert_array_equal(car.state, x0)


class _Result(NamedTuple):
    status: str


class _StubFilter(Explorer):
    """A filter whose every repair reports a given status."""

    filters = True

    def __init__(self, status: str) -> None:
        super().__init__([-1.0], [1.0])
        self.last = _Result(status)

    def propose(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros(1, dtype=torch.float64)


@pytest.mark.parametrize(
    ("status", "on_infeasible", "applied"),
    [
        ("solved", "skip", 5),
        ("unchanged", "skip", 5),
        ("fallback", "skip", 0),
        ("fallback", "apply", 5),
        ("failed", "skip", 0),
    ],
)
def test_algorithm4_applies_repaired_actions_and_skips_infeasible_by_default(
    car, status, on_infeasible, applied
):
    _, stats = explore_episode(
        car,
        OracleModel(car),
        _StubFilter(status),
        p=0.95,
        zeta=0.1,
        horizon=5,
        seed=0,
        on_infeasible=on_infeasible,
    )
    assert stats.applied == applied
    assert stats.infeasible == (5 if status == "fallback" else 0)
    assert stats.failed == (5 if status == "failed" else 0)


def test_bad_arguments_raise(car):
    explorer = RandomExplorer(car.action_low, car.action_high, seed=0)
    with pytest.raises(ValueError, match="on_infeasible"):
        explore_episode(
            car, OracleModel(car), explorer, p=0.9, zeta=0.1, horizon=5, seed=0, on_infeasible="maybe"
        )
    with pytest.raises(ValueError, match="horizon"):
        explore_episode(car, OracleModel(car), explorer, p=0.9, zeta=0.1, horizon=0, seed=0)


def test_patience_restarts_or_ends_a_stuck_episode(car):
    untrained = MatrixVariateGP(car.n, car.m)  # rejects everything: every state is stuck
    explorer = RandomExplorer(car.action_low, car.action_high, seed=0)
    starts = iter([np.array([-0.6, 0.0]), np.array([-0.55, 0.0]), np.array([-0.5, 0.0])])
    common = dict(p=0.95, zeta=0.1, horizon=12, seed=0, x0=np.array([-0.65, 0.0]), patience=4)
    _, stats = explore_episode(car, untrained, explorer, restart=lambda: next(starts), **common)
    assert (stats.attempts, stats.restarts, stats.applied) == (12, 2, 0)
    np.testing.assert_array_equal(car.state, [-0.55, 0.0])
    _, stats = explore_episode(car, untrained, explorer, **common)
    assert (stats.attempts, stats.restarts) == (4, 0)
    with pytest.raises(ValueError, match="patience"):
        explore_episode(car, untrained, explorer, **{**common, "patience": 0})
