"""Exploration with two inputs (m = 2) on the planar quadrotor, three barriers at once: the random and UCB explorers'
proposals in R², and safe-exploration episodes (Algorithm 3 with random and UCB proposals, Algorithm 4 with the
CBF-QP filter, one cone per barrier) that apply only admitted actions and never reach an unsafe state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safelearn.chance import ChanceConstraint
from safelearn.data import seed_data
from safelearn.envs.quadrotor2d import Quadrotor2DEnv
from safelearn.exploration import QPFilter, RandomExplorer, UCBExplorer
from safelearn.loop import Exploration, explore_episode
from safelearn.models import MatrixVariateGP, OracleModel

DT = torch.float64
ENV = Quadrotor2DEnv()
CONSTRAINT = ChanceConstraint(0.95, 0.1)
EXPLORE = ([-0.1, -0.3, 0.2, -0.3, -0.1, -0.3], [1.1, 0.3, 1.1, 0.3, 0.1, 0.3])  # conf/env: geometry.explore


@pytest.fixture(scope="module")
def gp() -> MatrixVariateGP:
    """The GP of the exploration comparison at a small size: 60 safe seed transitions (conf/env's seed box)."""
    low, high = [-0.2, -1.0, 0.15, -1.0, -0.45, -3.0], [1.2, 1.0, 1.2, 1.0, 0.45, 3.0]
    data = seed_data(ENV, 60, low, high, 10, 2, seed=0)
    return MatrixVariateGP(6, 2, iterations=40).fit(data.X, data.U, data.Xdot)


def test_random_and_ucb_propose_in_the_two_dimensional_box() -> None:
    random = RandomExplorer(ENV.action_low, ENV.action_high, seed=0)
    draws = torch.stack([random.propose(torch.zeros(6, dtype=DT)).u for _ in range(400)])
    assert draws.shape == (400, 2) and (draws.abs() <= 1).all()
    assert (
        abs(float(torch.corrcoef(draws.T)[0, 1])) < 0.15 and (draws.std(0) > 0.5).all()
    )  # both, independently
    ucb = UCBExplorer(OracleModel(ENV), ENV.action_low, ENV.action_high, n_candidates=16, seed=0)
    candidates = ucb.candidates()
    assert candidates.shape == (16 + 4, 2)  # the draws and the box's four corners (no grid for m = 2)
    corners = {tuple(c) for c in candidates[16:].tolist()}
    assert corners == {(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)}


def test_ucb_restricted_to_admitted_picks_the_best_admitted_pair_of_thrusts(gp: MatrixVariateGP) -> None:
    ucb = UCBExplorer(
        gp, ENV.action_low, ENV.action_high, n_candidates=32, seed=1, restrict_to_admitted=True,
        barriers=ENV.barriers, constraint=CONSTRAINT,
    )  # fmt: skip
    x = torch.tensor([0.5, 0.0, 0.6, 0.0, 0.0, 0.0], dtype=DT)
    state = ucb.generator.get_state()
    u = ucb.propose(x).u
    ucb.generator.set_state(state)
    candidates = ucb.candidates()
    c = CONSTRAINT.values(gp, ENV.barriers, x.expand(len(candidates), -1), candidates)
    score = torch.where(c < 0, ucb.acquisition(x, candidates), -torch.inf)
    assert (c < 0).any() and (c >= 0).any()  # the corners (full differential thrust) break the tilt condition
    torch.testing.assert_close(u, candidates[int(score.argmax())])


@pytest.mark.parametrize("kind", ["random", "ucb", "qp_filter"])
def test_an_exploration_episode_with_two_inputs_applies_only_admitted_actions_and_stays_safe(
    kind: str, gp: MatrixVariateGP
) -> None:
    """Algorithm 3 (random, UCB) and 4 (the CBF-QP filter, three cones in u ∈ R²) from the exploration box: every
    applied action is admitted under the GP's joint chance constraint, no state is unsafe."""
    base = RandomExplorer(ENV.action_low, ENV.action_high, seed=3)
    explorer = {
        "random": base,
        "ucb": UCBExplorer(gp, ENV.action_low, ENV.action_high, n_candidates=32, seed=3),
        "qp_filter": QPFilter(gp, ENV.barriers, ENV.action_low, ENV.action_high, CONSTRAINT, base=base),
    }[kind]
    rng = np.random.default_rng(4)

    def start() -> np.ndarray:
        return rng.uniform(*EXPLORE)

    settings = Exploration(40, "skip", 10, restart=start)
    data, stats = explore_episode(ENV, gp, explorer, CONSTRAINT, settings, seed=5, x0=start())
    assert stats.attempts == 40 and stats.unsafe_visits == 0 and stats.failed == 0
    assert (
        stats.applied == len(data) > 0 or kind == "ucb"
    )  # UCB's most informative thrusts may all be refused
    if len(data):
        assert data.U.shape[1] == 2 and ENV.is_safe(data.X).all()
        c = CONSTRAINT.values(gp, ENV.barriers, data.X, data.U)
        assert (c < 0).all()
    if kind == "qp_filter":
        assert stats.filtered > 0 and stats.applied > stats.attempts // 2  # the filter repairs, so most apply


def test_the_filter_holds_each_of_the_three_barriers_at_the_joint_confidence(gp: MatrixVariateGP) -> None:
    """(3.7) for a set of J = 3 barriers: each cone at p_J = 1 − (1 − p)/J (Boole), so the filter's c_value at its
    action is the joint constraint `ChanceConstraint.values` evaluates there, and every action it calls solved
    or unchanged is admitted jointly (not only at each barrier's own confidence p)."""
    filt = QPFilter(gp, ENV.barriers, ENV.action_low, ENV.action_high, CONSTRAINT)
    rng = np.random.default_rng(6)
    x = torch.as_tensor(rng.uniform(*EXPLORE, size=(24, 6)))
    results = filt.filter_batch(x, torch.as_tensor(rng.uniform(-1.0, 1.0, size=(24, 2))))
    c = CONSTRAINT.values(gp, ENV.barriers, x, torch.stack([r.u for r in results]))
    for result, value in zip(results, c.tolist(), strict=True):
        assert result.c_value == pytest.approx(value, abs=1e-9)
        assert (value < 0) == (result.status in ("solved", "unchanged"))
    assert sum(r.status == "solved" for r in results) >= 3
