"""The safe-exploration phase of Algorithms 3 and 4."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from safelearn.chance import ChanceConstraint
from safelearn.envs import SYSTEMS, MountainCarEnv
from safelearn.exploration.base import Explorer, Proposal
from safelearn.exploration.qp_filter import QPFilter
from safelearn.exploration.random_action import RandomExplorer
from safelearn.loop import Exploration, explore_episode
from safelearn.models.base import Jet
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel
from safelearn.safety import verify

CONSTRAINT = ChanceConstraint(0.95, 0.1)


@pytest.fixture
def car():
    return SYSTEMS["mountain_car"]()


def test_algorithm3_with_the_oracle_gathers_exact_data_and_stays_safe(car):
    explorer = RandomExplorer(car.action_low, car.action_high, seed=1, hold=5)
    data, stats = explore_episode(
        car, OracleModel(car), explorer, CONSTRAINT, Exploration(300), seed=0, x0=np.array([-0.7, 0.0])
    )
    assert stats.attempts == 300 and stats.applied + stats.rejected == 300
    assert stats.rejected > 0 and stats.applied > 0  # near x1 = -0.8 some random actions must be refused
    assert stats.unsafe_visits == 0
    assert len(data) == stats.applied - stats.clipped
    ubar = torch.cat([torch.ones(len(data), 1, dtype=torch.float64), data.U], dim=1)
    assert torch.allclose(data.Xdot, (car.dynamics(data.X) @ ubar[..., None])[..., 0], atol=1e-12)


def test_a_rejected_action_is_never_applied(car):
    untrained = MatrixVariateGP(car.n, car.m)  # prior only: far too uncertain to admit anything
    explorer = RandomExplorer(car.action_low, car.action_high, seed=0)
    x0 = np.array([-0.5, 0.0])
    data, stats = explore_episode(car, untrained, explorer, CONSTRAINT, Exploration(20), seed=0, x0=x0)
    assert (stats.applied, stats.rejected, len(data)) == (0, 20, 0)
    np.testing.assert_array_equal(car.state, x0)


def test_each_state_is_verified_on_one_cone_form_and_every_proposal_as_verify_decides(car, monkeypatch):
    """A rejection keeps x_t, so the next proposal reuses its form; each decision equals `verify`'s own."""
    model = OracleModel(car)
    forms, decisions = [], []
    form = CONSTRAINT.form

    def counted(model, barrier, x):
        forms.append(x.clone())
        return form(model, barrier, x)

    class Recording(RandomExplorer):
        def propose(self, x):
            proposal = super().propose(x)
            check = verify(model, car.barriers[0], x[None], proposal.u[None], CONSTRAINT.p, CONSTRAINT.zeta)
            decisions.append(bool(check.admit[0]))
            return proposal

    monkeypatch.setattr(ChanceConstraint, "form", lambda self, *args: counted(*args))
    explorer = Recording(car.action_low, car.action_high, seed=1, hold=5)
    x0 = np.array([-0.7, 0.0])  # at rest near x1 = -0.8: the strong pushes to the left are refused
    _, stats = explore_episode(car, model, explorer, CONSTRAINT, Exploration(300), seed=0, x0=x0)
    assert (
        stats.rejected > 0 and stats.applied > 0 and stats.applied <= len(forms) <= stats.applied + 1
    )  # x_0 and each new state
    assert not any(torch.equal(a, b) for a, b in itertools.pairwise(forms))  # a new form at a new state only
    assert stats.applied == sum(decisions) and stats.rejected == len(decisions) - sum(decisions)


class _StubFilter(Explorer):
    """A filter whose every repair is u = 0 with a given status; counts its resets."""

    def __init__(self, status: str) -> None:
        super().__init__([-1.0], [1.0])
        self.status = status
        self.resets = 0

    def propose(self, x: torch.Tensor) -> Proposal:
        return Proposal(torch.zeros(1, dtype=torch.float64), self.status)

    def reset(self) -> None:
        self.resets += 1


@pytest.mark.parametrize(
    ("model", "status", "on_infeasible", "applied"),
    [
        ("oracle", "solved", "skip", 5),  # admitted by the loop's own check too
        ("oracle", "unchanged", "skip", 5),
        ("prior", "solved", "skip", 0),  # the loop's check overrules a filter that claims success
        ("prior", "fallback", "skip", 0),
        ("prior", "fallback", "apply", 5),  # the thesis's literal Algorithm 4, line 16
        ("prior", "failed", "apply", 0),  # a failed filter is never applied
    ],
)
def test_algorithm4_applies_only_verified_or_explicitly_allowed_actions(
    car, model, status, on_infeasible, applied
):
    belief = OracleModel(car) if model == "oracle" else MatrixVariateGP(car.n, car.m)
    stub = _StubFilter(status)
    _, stats = explore_episode(car, belief, stub, CONSTRAINT, Exploration(5, on_infeasible), seed=0)
    assert stats.applied == applied
    assert stats.filtered == (5 if status == "solved" else 0)
    assert stats.infeasible == (5 if status == "fallback" else 0)
    assert stats.failed == (5 if status == "failed" else 0)
    assert stub.resets == 1


class _NaNModel(OracleModel):
    """The oracle with a non-finite posterior mean: every CBC form fails."""

    def jet(self, x: torch.Tensor) -> Jet:
        jet = super().jet(x)
        return jet._replace(M=torch.full_like(jet.M, float("nan")))


def test_a_failed_step_is_counted_once(car):
    # The QP filter fails on the non-finite model and the loop's own check fails on it too: one failure per step.
    model = _NaNModel(car)
    qp = QPFilter(model, car.barriers[0], car.action_low, car.action_high, CONSTRAINT)
    _, stats = explore_episode(car, model, qp, CONSTRAINT, Exploration(5), seed=0)
    assert qp.stats["qp/failures"] == 5
    assert (stats.attempts, stats.failed, stats.rejected, stats.applied) == (5, 5, 5, 0)
    assert stats.metrics()["explore/verify_failures"] == 5


def test_the_explorer_is_reset_at_every_start(car):
    stub = _StubFilter("fallback")
    starts = iter([np.array([-0.6, 0.0])] * 3)
    settings = Exploration(9, patience=3, restart=lambda: next(starts))
    _, stats = explore_episode(car, MatrixVariateGP(car.n, car.m), stub, CONSTRAINT, settings, seed=0)
    assert stats.restarts == 2 and stub.resets == 3


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="on_infeasible"):
        Exploration(5, on_infeasible="maybe")
    with pytest.raises(ValueError, match="horizon"):
        Exploration(0)
    with pytest.raises(ValueError, match="patience"):
        Exploration(5, patience=0)


def test_patience_restarts_or_ends_a_stuck_episode(car):
    untrained = MatrixVariateGP(car.n, car.m)  # rejects everything: every state is stuck
    explorer = RandomExplorer(car.action_low, car.action_high, seed=0)
    starts = iter([np.array([-0.6, 0.0]), np.array([-0.55, 0.0]), np.array([-0.5, 0.0])])
    common = dict(seed=0, x0=np.array([-0.65, 0.0]))
    restarting = Exploration(12, patience=4, restart=lambda: next(starts))
    _, stats = explore_episode(car, untrained, explorer, CONSTRAINT, restarting, **common)
    assert (stats.attempts, stats.restarts, stats.applied) == (12, 2, 0)
    np.testing.assert_array_equal(car.state, [-0.55, 0.0])
    _, stats = explore_episode(car, untrained, explorer, CONSTRAINT, Exploration(12, patience=4), **common)
    assert (stats.attempts, stats.restarts) == (4, 0)


def _overconfident(env):
    """A zero-variance belief that the car is pushed right with 1 per step²: it admits every proposal."""
    fake = type(
        "Fake",
        (),
        {
            "n": env.n,
            "m": env.m,
            "drift": staticmethod(lambda x: torch.stack((x[..., 1], torch.ones_like(x[..., 0])), dim=-1)),
            "gain": env.gain,
        },
    )()
    return OracleModel(fake)


def test_unsafe_visits_and_clipped_steps_are_counted_and_clipped_steps_never_stored():
    car = MountainCarEnv()
    x0 = np.array([-0.75, -0.04])
    explorer = RandomExplorer(
        [-1.0], [-0.5], seed=3, hold=1
    )  # always pushes left: into x1 < -0.8, to the wall
    data, stats = explore_episode(
        car, _overconfident(car), explorer, CONSTRAINT, Exploration(80), seed=0, x0=x0
    )
    # Replay independently on the true system with the same action sequence (everything was admitted).
    replay = RandomExplorer([-1.0], [-0.5], seed=3, hold=1)
    x, unsafe, clipped, kept = torch.as_tensor(x0)[None], 0, 0, 0
    for _ in range(80):
        step = car.transition(x, replay.propose(x[0]).u[None])
        unsafe += int(not bool(car.is_safe(step.state)[0]))
        clipped += int(step.clipped[0])
        kept += int(not step.clipped[0])
        x = step.state
    assert stats.applied == 80 and unsafe > 10 and clipped >= 1
    assert (stats.unsafe_visits, stats.clipped, len(data)) == (unsafe, clipped, kept)
    ubar = torch.cat([torch.ones(len(data), 1, dtype=torch.float64), data.U], dim=1)
    assert torch.allclose(data.Xdot, (car.dynamics(data.X) @ ubar[..., None])[..., 0], atol=1e-12)


class _Constant(Explorer):
    """Always proposes the same action u (m = 1)."""

    def __init__(self, u: float) -> None:
        super().__init__([-1.0], [1.0])
        self.u = u

    def propose(self, x: torch.Tensor) -> Proposal:
        return Proposal(torch.tensor([self.u], dtype=torch.float64))


def test_the_stored_action_is_the_applied_clipped_one(car):
    """A proposal just outside the box (a QP's tolerance) is clipped by the env; the data hold the applied u."""
    x0 = np.array([-0.5, 0.0])
    data, stats = explore_episode(
        car, OracleModel(car), _Constant(1.001), CONSTRAINT, Exploration(3), seed=0, x0=x0
    )
    assert stats.applied == len(data) == 3
    torch.testing.assert_close(data.U, torch.ones(3, 1, dtype=torch.float64), rtol=0, atol=0)
    ubar = torch.cat([torch.ones(len(data), 1, dtype=torch.float64), data.U], dim=1)
    assert torch.allclose(data.Xdot, (car.dynamics(data.X) @ ubar[..., None])[..., 0], atol=1e-12)


def test_patience_counts_only_consecutive_unapplied_proposals(car, monkeypatch):
    """Rejections alternating with applied steps never exhaust a patience of 2."""
    from safelearn import loop

    decisions = itertools.cycle([False, True])
    monkeypatch.setattr(loop, "admitted", lambda *args: next(decisions))
    settings = Exploration(10, patience=2)
    _, stats = explore_episode(
        car, OracleModel(car), _Constant(0.0), CONSTRAINT, settings, seed=0, x0=np.array([-0.5, 0.0])
    )
    assert (stats.attempts, stats.applied, stats.restarts) == (10, 5, 0)


def test_the_episode_ends_at_the_goal(car):
    """From x_1 = 0.44 at speed 0.05 one full push reaches the goal x_1 >= 0.45: one attempt, then the end."""
    x0 = np.array([0.44, 0.05])
    data, stats = explore_episode(
        car, OracleModel(car), _Constant(1.0), CONSTRAINT, Exploration(20), seed=0, x0=x0
    )
    assert (stats.attempts, stats.applied, stats.goal, len(data)) == (1, 1, True, 1)


def test_apply_on_infeasible_never_applies_an_action_whose_check_failed(car):
    """on_infeasible="apply" applies a QP fallback, but not when the loop's own check is not computable."""
    stub = _StubFilter("fallback")
    settings = Exploration(5, "apply")
    _, stats = explore_episode(car, _NaNModel(car), stub, CONSTRAINT, settings, seed=0)
    assert (stats.applied, stats.rejected, stats.failed, stats.infeasible) == (0, 5, 5, 5)
