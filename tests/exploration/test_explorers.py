"""Tests of the explorers: the shared contract (every registered explorer), RandomExplorer, UCBExplorer."""

import itertools
from collections.abc import Callable

import numpy as np
import pytest
import torch
from torch import Tensor

from safelearn import safety
from safelearn.agents import GaussianActor, RBFFeatures
from safelearn.agents.policy_explorer import PolicyExplorer
from safelearn.barriers import HalfSpaceBarrier
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv
from safelearn.exploration import EXPLORERS, Explorer, Proposal, QPFilter, RandomExplorer, UCBExplorer
from safelearn.exploration.base import PROPOSED
from safelearn.exploration.qp_filter import STATUSES
from safelearn.models import MatrixVariateGP, OracleModel
from safelearn.models.base import DynamicsModel, Jet, Posterior

DT = torch.float64
CONSTRAINT = ChanceConstraint(0.9, 0.1)


class FixedModel(DynamicsModel):
    """The same belief F ~ MN(M, B ⊗ A) at every state (enough for predict)."""

    def __init__(self, M: Tensor, B: Tensor, A: Tensor) -> None:
        self.M, self.B, self.A = M.to(DT), B.to(DT), A.to(DT)
        self.n, self.m = M.shape[0], M.shape[1] - 1

    def fit(self, X: Tensor, U: Tensor, Xdot: Tensor) -> "FixedModel":
        return self

    def posterior(self, x: Tensor) -> Posterior:
        b = x.shape[0]
        return Posterior(self.M.expand(b, -1, -1), self.B.expand(b, -1, -1), self.A)

    def cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        return self.B.expand(x1.shape[0], x2.shape[0], -1, -1)

    def jet(self, x: Tensor) -> Jet:
        raise NotImplementedError


class DoubleIntegrator2:
    """ṗ = v, v̇ = u1 + 0.5·u2 − 0.1·sin p: a control-affine system with n = 2, m = 2 (for the m = 2 filter)."""

    n, m = 2, 2

    def drift(self, x: Tensor) -> Tensor:
        return torch.stack([x[:, 1], -0.1 * torch.sin(x[:, 0])], dim=-1)

    def gain(self, x: Tensor) -> Tensor:
        g = torch.tensor([[0.0, 0.0], [1.0, 0.5]], dtype=DT)
        return g.expand(x.shape[0], -1, -1)


@pytest.fixture(scope="module")
def mountain_car() -> MountainCarEnv:
    return MountainCarEnv()


@pytest.fixture(scope="module")
def gp(mountain_car: MountainCarEnv) -> MatrixVariateGP:
    """A GP conditioned on 30 random Mountain Car transitions (no training: fast and deterministic)."""
    gen = torch.Generator().manual_seed(0)
    X = torch.rand(30, 2, generator=gen, dtype=DT) * torch.tensor([1.4, 0.14], dtype=DT)
    X = X + torch.tensor([-0.8, -0.07], dtype=DT)
    U = 2 * torch.rand(30, 1, generator=gen, dtype=DT) - 1
    Xdot = mountain_car.xdot(X, U)
    return MatrixVariateGP.from_hyperparameters(
        lengthscale=[0.3, 0.03], A=torch.eye(2) * 1e-6, Bbar=torch.eye(2), noise=1e-4, X=X, U=U, Xdot=Xdot
    )


def _factories(env: MountainCarEnv, gp: MatrixVariateGP) -> dict[str, Callable[[int], Explorer]]:
    """name -> seed -> explorer, covering every class in EXPLORERS."""
    lo, hi, barrier = env.action_low, env.action_high, env.barriers[0]
    di = DoubleIntegrator2()
    di_barrier = HalfSpaceBarrier(normal=(1.0, 0.0), offset=-1.0, k_alpha=(1.0, 2.0))
    return {
        "random": lambda s: RandomExplorer(lo, hi, seed=s),
        "random_hold": lambda s: RandomExplorer(lo, hi, seed=s, hold=4),
        "random_m2": lambda s: RandomExplorer([-1.0, -2.0], [1.0, 0.5], seed=s),
        "ucb": lambda s: UCBExplorer(gp, lo, hi, beta=2.0, n_candidates=16, seed=s),
        "ucb_admitted": lambda s: UCBExplorer(
            gp,
            lo,
            hi,
            beta=2.0,
            n_candidates=16,
            seed=s,
            restrict_to_admitted=True,
            barriers=barrier,
            constraint=CONSTRAINT,
        ),
        "qp_filter": lambda s: QPFilter(gp, barrier, lo, hi, CONSTRAINT, seed=s),
        "qp_filter_clarabel": lambda s: QPFilter(gp, barrier, lo, hi, CONSTRAINT, seed=s, method="clarabel"),
        "qp_filter_ucb": lambda s: QPFilter(
            gp, barrier, lo, hi, CONSTRAINT, base=UCBExplorer(gp, lo, hi, n_candidates=8, seed=s)
        ),
        "qp_filter_m2": lambda s: QPFilter(
            OracleModel(di), di_barrier, [-1.0, -1.0], [1.0, 1.0], CONSTRAINT, seed=s
        ),
        "policy": lambda s: PolicyExplorer(_actor(), lo, hi, seed=s),
    }


def _actor() -> GaussianActor:
    states = torch.rand(200, 2, generator=torch.Generator().manual_seed(0), dtype=DT) - 0.5
    return GaussianActor(RBFFeatures(n_components=40, seed=0).fit(states), 1, seed=0)


CONTRACT = [
    "random",
    "random_hold",
    "random_m2",
    "ucb",
    "ucb_admitted",
    "qp_filter",
    "qp_filter_clarabel",
    "qp_filter_ucb",
    "qp_filter_m2",
    "policy",
]


def _states(explorer: Explorer) -> list[Tensor]:
    gen = torch.Generator().manual_seed(1)
    x = torch.rand(6, 2, generator=gen, dtype=DT) * torch.tensor([1.2, 0.14], dtype=DT)
    return list(x + torch.tensor([-0.79, -0.07], dtype=DT))


@pytest.mark.parametrize("name", CONTRACT)
def test_explorer_contract(name: str, mountain_car: MountainCarEnv, gp: MatrixVariateGP) -> None:
    make = _factories(mountain_car, gp)[name]
    explorer = make(3)
    assert isinstance(explorer, Explorer)
    assert explorer.low.dtype == DT and explorer.low.shape == (explorer.m,)
    actions = []
    for x in _states(explorer):
        proposal = explorer.propose(x)
        assert isinstance(proposal, Proposal)
        u = proposal.u
        assert isinstance(u, Tensor) and u.dtype == DT and u.shape == (explorer.m,)
        assert torch.isfinite(u).all()
        assert (u >= explorer.low).all() and (u <= explorer.high).all()
        # A safety filter reports the QP's outcome (Algorithm 4); every other explorer a bare proposal.
        is_filter = isinstance(explorer, QPFilter)
        assert proposal.filtered == is_filter
        assert proposal.status in STATUSES if is_filter else proposal.status == PROPOSED
        actions.append(u)
    assert all(isinstance(k, str) and isinstance(v, int) for k, v in explorer.stats.items())
    assert sum(explorer.stats.values()) > 0
    explorer.reset_stats()
    assert set(explorer.stats.values()) <= {0}
    # Same seed, same actions; a gymnasium observation (numpy) is as good as a tensor.
    again = make(3)
    assert all(
        torch.equal(a, again.propose(x.numpy()).u) for a, x in zip(actions, _states(again), strict=True)
    )
    with pytest.raises(ValueError, match="x must be"):
        explorer.propose(torch.zeros(1, 2, dtype=DT))


def test_contract_covers_every_registered_explorer(mountain_car: MountainCarEnv, gp: MatrixVariateGP) -> None:
    covered = {type(_factories(mountain_car, gp)[name](0)) for name in CONTRACT}
    assert set(EXPLORERS.values()) | {PolicyExplorer} <= covered


# ------------------------------------------------------------------------------------------------ random


def test_random_is_uniform_in_the_box_and_seeded() -> None:
    explorer = RandomExplorer([-1.0, 0.0], [1.0, 0.5], seed=11)
    x = torch.zeros(3, dtype=DT)
    U = torch.stack([explorer.propose(x).u for _ in range(4000)])
    assert (U[:, 0] >= -1).all() and (U[:, 0] <= 1).all() and (U[:, 1] >= 0).all() and (U[:, 1] <= 0.5).all()
    torch.testing.assert_close(U.mean(0), torch.tensor([0.0, 0.25], dtype=DT), atol=0.03, rtol=0)
    torch.testing.assert_close(U.var(0), torch.tensor([4 / 12, 0.25 / 12], dtype=DT), rtol=0.08, atol=0)
    other = RandomExplorer([-1.0, 0.0], [1.0, 0.5], seed=12)
    assert not torch.equal(U[0], other.propose(x).u)
    assert explorer.stats == {"random/proposals": 4000, "random/draws": 4000}


def test_random_hold_repeats_each_draw() -> None:
    explorer = RandomExplorer(-1.0, 1.0, seed=0, hold=5)
    x = torch.zeros(2, dtype=DT)
    U = torch.stack([explorer.propose(x).u for _ in range(12)])[:, 0]
    assert torch.unique(U[:5]).numel() == 1 and torch.unique(U[5:10]).numel() == 1 and U[4] != U[5]
    assert U[10] != U[9] and U[10] == U[11]
    explorer.reset()  # a new episode draws afresh
    assert explorer.propose(x).u[0] != U[11]
    assert explorer.stats == {"random/proposals": 13, "random/draws": 4}


def test_policy_explorer_proposes_samples_of_the_policy() -> None:
    """Monte Carlo at one state, inside a box too wide to clip: the proposals have mean μ(x) and standard
    deviation σ(x) of the current policy, not its mean action alone."""
    actor = _actor()
    with torch.no_grad():
        actor.std_head.bias.fill_(1.0)  # σ ≈ 1.3
    explorer = PolicyExplorer(actor, -100.0, 100.0, seed=0)
    x = torch.tensor([0.1, -0.2], dtype=DT)
    U = torch.stack([explorer.propose(x).u for _ in range(2000)])[:, 0]
    mean, std = (float(t.detach()[0, 0]) for t in actor(x[None]))
    assert abs(float(U.mean()) - mean) < 4 * std / 2000**0.5
    assert abs(float(U.std()) / std - 1) < 0.05


def test_random_hold_hands_out_copies_of_the_held_action() -> None:
    explorer = RandomExplorer(-1.0, 1.0, seed=0, hold=3)
    x = torch.zeros(2, dtype=DT)
    u = explorer.propose(x).u
    held = u.clone()
    u += 5.0  # a caller that works on its action in place
    assert torch.equal(explorer.propose(x).u, held)


def test_explorers_given_one_generator_draw_from_it_in_turn() -> None:
    """A torch.Generator passed as the seed is used, not copied: two explorers sharing it take its draws in
    turn, U(low, high) = low + (high − low)·rand."""
    low, high = torch.tensor([-1.0, 0.0], dtype=DT), torch.tensor([1.0, 0.5], dtype=DT)
    shared = torch.Generator().manual_seed(5)
    a, b = RandomExplorer(low, high, seed=shared), RandomExplorer(low, high, seed=shared)
    x = torch.zeros(2, dtype=DT)
    got = [a.propose(x).u, b.propose(x).u, a.propose(x).u]
    twin = torch.Generator().manual_seed(5)
    expected = [low + (high - low) * torch.rand(2, generator=twin, dtype=DT) for _ in range(3)]
    assert all(torch.equal(g, e) for g, e in zip(got, expected, strict=True))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(low=[1.0], high=[0.0]), "low must be strictly below high"),
        (dict(low=[0.0, 0.0], high=[1.0]), "same length"),
        (dict(low=[-np.inf], high=[1.0]), "finite"),
        (dict(low=[0.0], high=[1.0], hold=0), "hold"),
        (dict(low=[0.0], high=[1.0], seed=1.5), "seed"),
    ],
)
def test_random_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        RandomExplorer(**kwargs)


# ------------------------------------------------------------------------------------------------ UCB


def _ucb_model() -> FixedModel:
    """n = m = 2: mean μ = (0.1, 0.2) + u, largest at u = (1, 1); Var scale ūᵀBū = (1 − u1 − 0.5u2)²,
    largest at u = (−1, −1)."""
    M = torch.tensor([[0.1, 1.0, 0.0], [0.2, 0.0, 1.0]])
    w = torch.tensor([1.0, -1.0, -0.5])
    return FixedModel(M, torch.outer(w, w), torch.eye(2))


@pytest.mark.parametrize(("beta", "expected"), [(0.0, [1.0, 1.0]), (100.0, [-1.0, -1.0])])
def test_ucb_trades_mean_against_variance(beta: float, expected: list[float]) -> None:
    explorer = UCBExplorer(_ucb_model(), [-1.0, -1.0], [1.0, 1.0], beta=beta, n_candidates=50, seed=0)
    u = explorer.propose(torch.zeros(2, dtype=DT)).u
    assert torch.equal(u, torch.tensor(expected, dtype=DT))  # the corners are candidates
    assert explorer.stats["ucb/proposals"] == 1


def test_ucb_acquisition_is_315_with_scale() -> None:
    model = _ucb_model()
    scale = torch.tensor([2.0, 0.5], dtype=DT)
    explorer = UCBExplorer(model, [-1.0, -1.0], [1.0, 1.0], beta=0.7, scale=scale, seed=0)
    u = torch.tensor([[0.3, -0.2], [-1.0, 1.0]], dtype=DT)
    mean, cov = model.predict(torch.zeros(2, 2, dtype=DT), u)
    sigma = torch.diagonal(cov, dim1=-2, dim2=-1).sqrt()
    expected = (mean / scale).norm(dim=-1) + 0.7 * (sigma / scale).norm(dim=-1)
    torch.testing.assert_close(explorer.acquisition(torch.zeros(2, dtype=DT), u), expected)


def test_ucb_m1_grid_finds_the_exact_maximiser() -> None:
    # n = m = 1, μ = 0.5 + u, σ = |1 − u|: A(u) = |0.5 + u| + 3|1 − u| is largest at u = −1.
    model = FixedModel(torch.tensor([[0.5, 1.0]]), torch.tensor([[1.0, -1.0], [-1.0, 1.0]]), torch.eye(1))
    explorer = UCBExplorer(model, -1.0, 1.0, beta=3.0, n_candidates=1, seed=0)
    assert explorer.candidates().shape == (1 + 2 + 21, 1)
    assert float(explorer.propose(torch.zeros(1, dtype=DT)).u[0]) == -1.0


def test_ucb_restricted_to_admitted(mountain_car: MountainCarEnv) -> None:
    env = mountain_car
    model = OracleModel(env)
    kwargs = dict(beta=1.0, n_candidates=64, seed=0, restrict_to_admitted=True, barriers=env.barriers)
    # A state where only part of the box is admitted: E[CBC] = c0 + c1·u crosses ζ inside [-1, 1].
    x = torch.tensor([-0.5, 0.0], dtype=DT)
    form = safety.cbc_form(model, env.barriers[0], x)
    zeta = float(form.c[0, 0])  # admitted iff c1·u > 0 (c1 = α > 0): the positive actions
    constraint = ChanceConstraint(0.9, zeta)
    explorer = UCBExplorer(model, env.action_low, env.action_high, constraint=constraint, **kwargs)
    free = UCBExplorer(
        model,
        env.action_low,
        env.action_high,
        constraint=constraint,
        **{**kwargs, "restrict_to_admitted": False},
    )
    u, u_free = explorer.propose(x).u, free.propose(x).u
    assert float(u[0]) > 0
    assert float(safety.chance_constraint(form, u, 0.9, zeta)[0]) < 0
    assert float(u_free[0]) < 0  # unrestricted, ‖μ‖ = |α u − β cos 3x1| is largest at u = −1 here
    # Nothing admitted: the least-violating candidate (the largest action) and a counted event.
    hopeless = UCBExplorer(
        model, env.action_low, env.action_high, constraint=ChanceConstraint(0.9, zeta + 1.0), **kwargs
    )
    assert float(hopeless.propose(x).u[0]) == 1.0
    assert hopeless.stats["ucb/none_admitted"] == 1


class Predicting(FixedModel):
    """n = m = 1 with a given predict(u) -> (mean (N, 1), variance (N,)) (the state is ignored)."""

    def __init__(self, predict: Callable[[Tensor], tuple[Tensor, Tensor]]) -> None:
        super().__init__(torch.zeros(1, 2), torch.eye(2), torch.eye(1))
        self._predict = predict

    def predict(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        mean, var = self._predict(u)
        return mean, var[:, None, None]


class ScriptedConstraint:
    """A chance constraint whose c(x, u) is given (enough for UCBExplorer's restriction)."""

    def __init__(self, c: Callable[[Tensor], Tensor]) -> None:
        self.c = c

    def values(self, model, barriers, x: Tensor, u: Tensor) -> Tensor:
        return self.c(u)


def test_ucb_skips_candidates_the_model_cannot_predict() -> None:
    """μ = u, σ = 0, but no prediction (NaN) for u > 0.5: the best finite candidate, u = −1, is chosen."""
    model = Predicting(lambda u: (torch.where(u > 0.5, torch.nan, u), torch.zeros(u.shape[0], dtype=DT)))
    explorer = UCBExplorer(model, -1.0, 1.0, beta=1.0, n_candidates=8, seed=0)
    assert float(explorer.propose(torch.zeros(1, dtype=DT)).u[0]) == -1.0


def test_ucb_counts_a_variance_rounded_below_zero_as_zero() -> None:
    """A(u) = |0.5 + u| + β·σ with σ² = 0 except −1e-18 (rounding) at u = 1: u = 1 still scores 1.5, the best."""
    model = Predicting(lambda u: (0.5 + u, torch.where(u[:, 0] == 1.0, -1e-18, 0.0).to(DT)))
    explorer = UCBExplorer(model, -1.0, 1.0, beta=1.0, n_candidates=8, seed=0)
    assert float(explorer.propose(torch.zeros(1, dtype=DT)).u[0]) == 1.0


def test_ucb_does_not_admit_a_candidate_on_the_boundary_c_equal_zero() -> None:
    """(3.7) admits c < 0: the best-scored candidate u = 1 has c = 0 exactly, every other c = −1, so the
    choice is the best of the others (a brute-force arg max over the same candidates)."""
    model = Predicting(lambda u: (0.5 + u, torch.zeros(u.shape[0], dtype=DT)))
    constraint = ScriptedConstraint(lambda u: torch.where(u[:, 0] == 1.0, 0.0, -1.0).to(DT))
    barrier = HalfSpaceBarrier(normal=(1.0,), offset=-1.0, k_alpha=(1.0,), relative_degree=1)

    def make() -> UCBExplorer:
        kwargs = dict(beta=0.0, n_candidates=8, seed=0, restrict_to_admitted=True)
        return UCBExplorer(model, -1.0, 1.0, barriers=barrier, constraint=constraint, **kwargs)

    candidates = make().candidates()[:, 0]
    best_other = float(candidates[candidates < 1.0].max())
    explorer = make()
    assert float(explorer.propose(torch.zeros(1, dtype=DT)).u[0]) == best_other < 1.0
    assert explorer.stats["ucb/none_admitted"] == 0


@pytest.mark.parametrize("m", [6, 7])
def test_ucb_scores_every_box_corner_up_to_six_inputs(m: int) -> None:
    """Besides the random candidates, the 2^m corners of the box for m <= 6 (none beyond)."""
    model = FixedModel(torch.zeros(1, m + 1), torch.eye(m + 1), torch.eye(1))
    low, high = -torch.ones(m, dtype=DT), 2 * torch.ones(m, dtype=DT)
    candidates = UCBExplorer(model, low, high, n_candidates=5, seed=0).candidates()
    corners = torch.tensor(list(itertools.product([-1.0, 2.0], repeat=m)), dtype=DT)
    assert candidates.shape == (5 + (len(corners) if m <= 6 else 0), m)
    if m <= 6:
        assert all((candidates == corner).all(1).any() for corner in corners)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(beta=-1.0), "beta"),
        (dict(n_candidates=0), "n_candidates"),
        (dict(n_grid=1), "n_grid"),
        (dict(scale=[1.0, -1.0]), "scale"),
        (dict(restrict_to_admitted=True), "restrict_to_admitted"),
    ],
)
def test_ucb_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        UCBExplorer(_ucb_model(), [-1.0, -1.0], [1.0, 1.0], **kwargs)
