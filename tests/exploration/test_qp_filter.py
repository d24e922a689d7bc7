"""Tests of the CBF-QP safety filter (3.17): the projection, the fallback rule, QPFilter with real models.

References: the dense grid of qp_instances and, for the integration tests, the true CBC of
Mountain Car (ecbf.true_cbc) under the oracle model.
"""

import math

import numpy as np
import pytest
import torch

from safelearn import safety
from safelearn.chance import ChanceConstraint
from safelearn.ecbf import true_cbc
from safelearn.envs import MountainCarEnv
from safelearn.exploration import Proposal, QPFilter, QPResult, RandomExplorer, SOCPWorkspace, solve_qp_filter
from safelearn.exploration.qp_filter import STAT_KEYS
from safelearn.models import Jet, MatrixVariateGP, OracleModel

from .qp_instances import GRIDS, HIGH, KAPPA, LOW, MARGIN, ZETA, cone, cone_set, instance, values

DT = torch.float64
P = 0.9
CONSTRAINT = ChanceConstraint(P, 0.1)


def admitted_by_safety(c: np.ndarray, L: np.ndarray, zeta: float, u: torch.Tensor) -> bool:
    """The library's own check, safety.chance_constraint (3.7), on a CBCForm built from (c, L)."""
    ct, Lt = torch.as_tensor(c)[None], torch.as_tensor(L)[None]
    form = safety.CBCForm(ct, Lt @ Lt.mT, Lt, torch.tensor([True]))
    return bool(safety.chance_constraint(form, u[None], P, zeta)[0] < 0)


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("method", ["auto", "clarabel"])
def test_admitted_reference_is_returned_bit_for_bit(m: int, method: str) -> None:
    rng = np.random.default_rng(0)
    stats: dict[str, int] = {}
    for _ in range(20):
        c, L = rng.normal(size=1 + m), 0.1 * rng.normal(size=(1 + m, 1 + m))
        u_ref = torch.tensor(rng.uniform(-1, 1, size=m), dtype=DT)
        zeta = float(-cone(c, L, KAPPA, 0.0, u_ref.numpy()[None])[0] - 0.01)  # c(u_ref) = -0.01
        res = solve_qp_filter(c, L, KAPPA, zeta, LOW[m], HIGH[m], u_ref, MARGIN, method, stats=stats)
        assert res.status == "unchanged"
        assert torch.equal(res.u, u_ref) and res.u.dtype == DT
        assert res.u.numpy().tobytes() == u_ref.numpy().tobytes()
        assert res.c_value == pytest.approx(-0.01, abs=1e-12)
    assert stats["qp/unchanged"] == stats["qp/calls"] == 20
    assert stats.get("qp/socp", 0) == 0


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("kind", ["feasible", "sliver"])
def test_returns_an_admitted_action_whenever_the_box_holds_one(m: int, kind: str) -> None:
    rng = np.random.default_rng(1 + m)
    stats: dict[str, int] = {}
    workspace = SOCPWorkspace()
    for _ in range(40):
        c, L, zeta, u_ref = instance(rng, m, kind)
        res = solve_qp_filter(
            c, L, KAPPA, zeta, LOW[m], HIGH[m], u_ref, MARGIN, workspace=workspace, stats=stats
        )
        u = res.u.numpy()
        assert res.status == "solved", (c, L, zeta, u_ref, res)
        assert res.c_value <= -MARGIN and res.c_value == pytest.approx(cone(c, L, KAPPA, zeta, u[None])[0])
        assert np.all(u >= LOW[m]) and np.all(u <= HIGH[m])
        assert admitted_by_safety(c, L, zeta, res.u)
    assert stats["qp/solves"] == 40 and stats.get("qp/fallbacks", 0) == 0


@pytest.mark.parametrize("m", [1, 2])
@pytest.mark.parametrize("method", ["auto", "clarabel"])
def test_is_the_nearest_admitted_action(m: int, method: str) -> None:
    """No admitted grid point is closer to u_ref than the returned action (which is itself admitted)."""
    rng = np.random.default_rng(10 + m)
    tol = 1e-9
    workspace = SOCPWorkspace()
    for kind in ["feasible"] * 25 + ["sliver"] * 5:
        c, L, zeta, u_ref = instance(rng, m, kind)
        res = solve_qp_filter(c, L, KAPPA, zeta, LOW[m], HIGH[m], u_ref, MARGIN, method, workspace=workspace)
        values = cone(c, L, KAPPA, zeta, GRIDS[m])
        feasible = GRIDS[m][values <= -MARGIN]
        d_grid = np.linalg.norm(feasible - u_ref, axis=1).min()
        d = float(np.linalg.norm(res.u.numpy() - u_ref))
        assert res.c_value <= -MARGIN
        assert d <= d_grid + tol, (kind, d, d_grid)
        spacing = 2.0 / (GRIDS[m].shape[0] ** (1 / m) - 1)
        if kind == "feasible":  # a fat set has admitted grid points next to the optimum
            assert d >= d_grid - 2 * spacing


@pytest.mark.parametrize("m", [1, 2])
def test_non_finite_inputs_fail_without_exception(m: int) -> None:
    rng = np.random.default_rng(4)
    c, L, zeta, u_ref = instance(rng, m, "feasible")
    low, high = np.full(m, 0.2), np.full(m, 1.0)  # the box does not contain 0
    stats: dict[str, int] = {}
    bad_c, bad_L = c.copy(), L.copy()
    bad_c[0], bad_L[-1, -1] = np.nan, np.inf
    for args in [
        (bad_c, L, KAPPA, zeta),
        (c, bad_L, KAPPA, zeta),
        (c, L, math.nan, zeta),
        (c, L, KAPPA, math.inf),
    ]:
        res = solve_qp_filter(*args, low, high, u_ref, MARGIN, stats=stats)
        assert res.status == "failed" and math.isnan(res.c_value)
        assert torch.equal(res.u, torch.full((m,), 0.2, dtype=DT))  # the box action closest to zero
    # A non-finite reference with usable data: the c-minimising box action, still reported as failed.
    res = solve_qp_filter(c, L, KAPPA, zeta, LOW[m], HIGH[m], np.full(m, np.nan), MARGIN, stats=stats)
    assert res.status == "failed" and torch.isfinite(res.u).all()
    assert res.c_value <= cone(c, L, KAPPA, zeta, GRIDS[m]).min() + 1e-7
    assert stats["qp/failures"] == 5 and stats["qp/calls"] == 5


def test_reference_outside_the_box_is_projected_into_it() -> None:
    c, L = np.array([1.0, 0.0]), np.zeros((2, 2))  # c(u) = ζ − 1: every action admitted for ζ = 0.5
    res = solve_qp_filter(c, L, KAPPA, 0.5, LOW[1], HIGH[1], np.array([3.0]), MARGIN)
    assert res.status == "solved" and float(res.u[0]) == 1.0


def test_bad_arguments_raise() -> None:
    c, L = np.zeros(3), np.zeros((3, 3))
    with pytest.raises(ValueError, match="method"):
        solve_qp_filter(c, L, KAPPA, 0.1, LOW[2], HIGH[2], np.zeros(2), method="cvxpy")
    with pytest.raises(ValueError, match="closed_form"):
        solve_qp_filter(c, L, KAPPA, 0.1, LOW[2], HIGH[2], np.zeros(2), method="closed_form")
    with pytest.raises(ValueError, match="shapes"):
        solve_qp_filter(c[:2], L, KAPPA, 0.1, LOW[2], HIGH[2], np.zeros(2))
    with pytest.raises(ValueError, match="low"):
        solve_qp_filter(c, L, KAPPA, 0.1, HIGH[2], LOW[2], np.zeros(2))
    with pytest.raises(ValueError, match="margin"):
        solve_qp_filter(c, L, KAPPA, 0.1, LOW[2], HIGH[2], np.zeros(2), margin=-1.0)
    with pytest.raises(ValueError, match="kappa must be >= 0"):
        solve_qp_filter(c, L, -1.0, 0.1, LOW[2], HIGH[2], np.zeros(2))
    with pytest.raises(ValueError, match="strictly below"):
        solve_qp_filter(c, L, KAPPA, 0.1, LOW[2], np.array([-1.0, 1.0]), np.zeros(2))


@pytest.mark.parametrize("method", ["closed_form", "clarabel"])
def test_a_zero_margin_is_allowed_and_the_projection_ends_on_the_boundary(method: str) -> None:
    """margin >= 0: with margin 0 the projection of r = 1 onto c(u) = u − 0.3 <= 0 is u = 0.3."""
    c, L = np.array([0.3 + ZETA, -1.0]), np.zeros((2, 2))
    res = solve_qp_filter(c, L, KAPPA, ZETA, LOW[1], HIGH[1], np.array([1.0]), 0.0, method)
    assert res.status == "solved" and -1e-9 <= res.c_value <= 0.0
    assert float(res.u[0]) == pytest.approx(0.3, abs=1e-9)


def test_unusable_data_give_the_box_action_nearest_zero_on_either_side_of_it() -> None:
    """The failed result is clip(0, low, high) per input: the lower bound above 0, the upper bound below it, 0
    inside (a box at negative actions included, which the boxes above never are)."""
    low, high = np.array([0.2, -1.0, -1.0]), np.array([1.0, -0.3, 1.0])
    c, L = np.full(4, np.nan), np.zeros((4, 4))
    res = solve_qp_filter(c, L, KAPPA, ZETA, low, high, np.zeros(3), MARGIN)
    assert res.status == "failed" and math.isnan(res.c_value) and res.u.tolist() == [0.2, -0.3, 0.0]


@pytest.mark.parametrize("method", ["closed_form", "clarabel"])
def test_several_cones_count_one_status_per_call_and_a_non_finite_reference_fails(method: str) -> None:
    """m = 1, two cones: "solved" iff the grid holds an admitted action, else "fallback", each counted once in its
    own counter; a NaN reference: "failed", counted as a failure, with the box minimiser of max_j c_j."""
    rng = np.random.default_rng(31)
    stats: dict[str, int] = {}
    statuses = []
    for i in range(12):
        c, L, zeta, u_ref = cone_set(rng, 1, 2, ("feasible", "infeasible", "each")[i % 3])
        res = solve_qp_filter(c, L, KAPPA, zeta, LOW[1], HIGH[1], u_ref, MARGIN, method, stats=stats)
        admitted = (values(c, L, KAPPA, zeta, GRIDS[1]).max(0) <= -MARGIN).any()
        assert res.status == ("solved" if admitted else "fallback")
        statuses.append(res.status)
    res = solve_qp_filter(c, L, KAPPA, zeta, LOW[1], HIGH[1], np.array([np.nan]), MARGIN, method, stats=stats)
    assert res.status == "failed" and res.c_value <= values(c, L, KAPPA, zeta, GRIDS[1]).max(0).min() + 1e-8
    assert 3 <= statuses.count("solved") <= 9
    assert stats["qp/calls"] == 13 and stats["qp/failures"] == 1
    assert stats["qp/solves"] == statuses.count("solved")
    assert stats["qp/fallbacks"] == statuses.count("fallback")


@pytest.mark.parametrize("method", ["closed_form", "clarabel"])
@pytest.mark.parametrize(("r", "expected"), [(0.25, 0.3), (0.75, 0.7), (0.5, 0.5)])
def test_a_reference_inside_every_cone_but_within_the_margin_of_one_is_moved_out_by_the_margin(
    method, r, expected
):
    """m = 1, two deterministic cones c₁(u) = ζ − u and c₂(u) = u − 1 + ζ (ζ = 0.1) with margin 0.2: the
    admitted set c_j ≤ −0.2 is [0.3, 0.7]. At r = 0.25, c₁ = −0.15 < 0 but > −0.2, so r is repaired to 0.3
    (and 0.75 to 0.7); r = 0.5 is left unchanged. The nearest admitted point is checked on a grid too."""
    c = np.array([[0.0, 1.0], [1.0, -1.0]])  # E[CBC_j] = c_jᵀū, and with L = 0, c_j(u) = ζ − c_jᵀū
    L = np.zeros((2, 2, 2))
    res = solve_qp_filter(c, L, KAPPA, 0.1, LOW[1], HIGH[1], np.array([r]), 0.2, method)
    grid = np.linspace(-1.0, 1.0, 200_001)
    worst = np.maximum(0.1 - grid, grid - 1.0 + 0.1)
    nearest = grid[worst <= -0.2][np.argmin(np.abs(grid[worst <= -0.2] - r))]
    assert nearest == pytest.approx(expected, abs=1e-5)
    assert float(res.u[0]) == pytest.approx(expected, abs=1e-6)
    assert res.status == ("unchanged" if r == 0.5 else "solved") and res.c_value <= -0.2 + 1e-6


# ------------------------------------------------------------------------------ QPFilter with real models


@pytest.fixture(scope="module")
def mountain_car() -> MountainCarEnv:
    return MountainCarEnv()


def band_states(env: MountainCarEnv, zeta: float, count: int, seed: int) -> torch.Tensor:
    """Safe states where the oracle's E[CBC] = c0 + c1·u crosses ζ inside the action box (the filter acts)."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(20000, 2, generator=gen, dtype=DT) * torch.tensor([1.4, 0.14], dtype=DT)
    x = x + torch.tensor([-0.8, -0.07], dtype=DT)
    form = safety.cbc_form(OracleModel(env), env.barriers[0], x)
    c0, c1 = form.c[:, 0], form.c[:, 1]
    crossing = (c0 - c1.abs() < zeta) & (c0 + c1.abs() > zeta + 1e-4)
    return x[crossing][:count]


def test_filter_on_mountain_car_admits_only_true_cbc_above_zeta(mountain_car: MountainCarEnv) -> None:
    env, zeta = mountain_car, 0.1
    model = OracleModel(env)
    filt = QPFilter(model, env.barriers[0], env.action_low, env.action_high, CONSTRAINT, seed=0)
    states = torch.cat(
        [band_states(env, zeta, 40, seed=0), torch.tensor([[-0.5, 0.0], [-0.79, -0.07]], dtype=DT)]
    )
    statuses = []
    for x in states:
        proposal = filt.propose(x)
        assert isinstance(proposal, Proposal) and proposal.filtered
        u = proposal.u
        assert u.shape == (1,) and env.action_low[0] <= float(u[0]) <= env.action_high[0]
        cbc = float(true_cbc(env.barriers[0], env.drift, env.gain, x[None], u[None])[0])
        if proposal.status in ("solved", "unchanged"):
            assert cbc > zeta
        else:  # fallback: no action in the box reaches ζ (oracle: the best action is the fallback)
            assert proposal.status == "fallback" and cbc <= zeta + MARGIN
        statuses.append(proposal.status)
    assert statuses.count("solved") >= 10  # the band was really exercised
    assert statuses.count("fallback") >= 1  # (-0.79, -0.07) is too fast to stop
    assert sum(filt.stats[k] for k in ("qp/unchanged", "qp/solves", "qp/fallbacks")) == filt.stats["qp/calls"]


def test_filter_is_deterministic_and_counts(mountain_car: MountainCarEnv) -> None:
    env = mountain_car
    states = band_states(env, 0.1, 15, seed=1)

    def run(seed: int) -> torch.Tensor:
        base = RandomExplorer(env.action_low, env.action_high, seed=seed, hold=3)
        filt = QPFilter(
            OracleModel(env), env.barriers[0], env.action_low, env.action_high, CONSTRAINT, base=base
        )
        return torch.stack([filt.propose(x).u for x in states])

    assert torch.equal(run(7), run(7))
    assert not torch.equal(run(7), run(8))


def test_filter_reports_a_failed_model_and_keeps_going(mountain_car: MountainCarEnv) -> None:
    class BrokenOracle(OracleModel):
        def jet(self, x: torch.Tensor) -> Jet:
            jet = super().jet(x)
            return jet._replace(M=torch.full_like(jet.M, math.nan))

    env = mountain_car
    filt = QPFilter(BrokenOracle(env), env.barriers[0], env.action_low, env.action_high, CONSTRAINT)
    x = torch.tensor([-0.5, 0.0], dtype=DT)
    proposal = filt.propose(x)
    assert proposal.status == "failed" and torch.equal(proposal.u, torch.zeros(1, dtype=DT))
    result = filt.filter(x, torch.tensor([0.5], dtype=DT))
    assert isinstance(result, QPResult) and result.status == "failed" and math.isnan(result.c_value)
    assert filt.stats["qp/failures"] == 2 and filt.stats["qp/calls"] == 2
    filt.reset_stats()
    assert filt.stats == dict.fromkeys(STAT_KEYS, 0)


def test_filter_batch_is_the_filter_row_by_row(mountain_car: MountainCarEnv) -> None:
    """One batched form for b states gives each state's own result; a failed row fails alone."""

    class HalfBroken(OracleModel):  # NaN drift at positions above -0.3
        def jet(self, x: torch.Tensor) -> Jet:
            jet = super().jet(x)
            return jet._replace(M=torch.where((x[:, 0] > -0.3)[:, None, None], math.nan, jet.M))

    env = mountain_car
    states = torch.cat([band_states(env, 0.1, 30, seed=2), torch.tensor([[-0.2, 0.0]], dtype=DT)])
    u_ref = torch.linspace(-1.0, 1.0, states.shape[0], dtype=DT)[:, None]
    one, batch = (
        QPFilter(HalfBroken(env), env.barriers[0], env.action_low, env.action_high, CONSTRAINT)
        for _ in range(2)
    )
    results = batch.filter_batch(states, u_ref)
    for x, u, result in zip(states, u_ref, results, strict=True):
        alone = one.filter(x, u)
        assert result.status == alone.status and (result.status == "failed") == bool(x[0] > -0.3)
        torch.testing.assert_close(result.u, alone.u, rtol=0, atol=1e-9)
    assert batch.stats == one.stats and results[-1].status == "failed"


def test_filter_with_clarabel_matches_closed_form(mountain_car: MountainCarEnv) -> None:
    env = mountain_car
    states = band_states(env, 0.1, 15, seed=2)
    kwargs = dict(constraint=CONSTRAINT, seed=3)
    exact = QPFilter(
        OracleModel(env), env.barriers[0], env.action_low, env.action_high, method="closed_form", **kwargs
    )
    socp = QPFilter(
        OracleModel(env), env.barriers[0], env.action_low, env.action_high, method="clarabel", **kwargs
    )
    statuses = []
    for x in states:
        a, b = exact.propose(x), socp.propose(x)
        assert a.status == b.status
        assert float(a.u[0]) == pytest.approx(float(b.u[0]), abs=1e-8)
        statuses.append(a.status)
    assert "solved" in statuses  # the band states make the filter move the action
    assert socp.stats["qp/socp"] >= statuses.count("solved") and exact.stats["qp/socp"] == 0


def test_filter_rejects_bad_arguments(mountain_car: MountainCarEnv) -> None:
    env = mountain_car
    model = OracleModel(env)
    with pytest.raises(ValueError, match="method"):
        QPFilter(model, env.barriers[0], env.action_low, env.action_high, CONSTRAINT, method="closed_form2")
    with pytest.raises(ValueError, match="constraint must be a ChanceConstraint"):
        QPFilter(model, env.barriers[0], env.action_low, env.action_high, (0.9, 0.1))
    with pytest.raises(ValueError, match="base explorer"):
        QPFilter(
            model,
            env.barriers[0],
            env.action_low,
            env.action_high,
            CONSTRAINT,
            base=RandomExplorer([0, 0], [1, 1]),
        )


def test_filter_with_a_gp_returns_actions_that_verify_admits(mountain_car: MountainCarEnv) -> None:
    """With a GP (L != 0, a genuine cone) every solved/unchanged action passes safety.verify (3.7)."""
    env, zeta = mountain_car, 0.1
    gen = torch.Generator().manual_seed(0)
    X = torch.rand(40, 2, generator=gen, dtype=DT) * torch.tensor([1.4, 0.14], dtype=DT)
    X = X + torch.tensor([-0.8, -0.07], dtype=DT)
    U = 2 * torch.rand(40, 1, generator=gen, dtype=DT) - 1
    gp = MatrixVariateGP.from_hyperparameters(
        lengthscale=[0.3, 0.03],
        A=torch.eye(2) * 1e-7,
        Bbar=torch.eye(2),
        noise=1e-4,
        X=X,
        U=U,
        Xdot=env.xdot(X, U),
    )
    # States where c(x, -1) and c(x, +1) differ in sign: the filter has to move the action.
    x = torch.rand(30000, 2, generator=gen, dtype=DT) * torch.tensor([1.4, 0.14], dtype=DT)
    x = x + torch.tensor([-0.8, -0.07], dtype=DT)
    form = safety.cbc_form(gp, env.barriers[0], x)
    lo_c = safety.chance_constraint(form, torch.tensor([-1.0], dtype=DT), P, zeta)
    hi_c = safety.chance_constraint(form, torch.tensor([1.0], dtype=DT), P, zeta)
    states = x[(lo_c < 0) != (hi_c < 0)][:25]
    assert states.shape[0] >= 10
    constraint = ChanceConstraint(P, zeta)
    filt = QPFilter(gp, env.barriers[0], env.action_low, env.action_high, constraint, seed=0)
    twin = QPFilter(gp, env.barriers[0], env.action_low, env.action_high, constraint, seed=0)
    reference = RandomExplorer(env.action_low, env.action_high, seed=0)  # twin's default base, same stream
    solved = 0
    for xi in states:
        result = filt.filter(xi, reference.propose(xi).u)
        proposal = twin.propose(xi)  # propose = filter(the base's proposal), with the QP's status
        assert torch.equal(proposal.u, result.u) and proposal.status == result.status
        check = safety.verify(gp, env.barriers[0], xi, result.u, P, zeta)
        assert bool(check.admit[0]) == (result.status in ("solved", "unchanged")), result
        assert float(check.c[0]) == pytest.approx(result.c_value, abs=1e-12)
        solved += result.status == "solved"
    assert solved >= 5
