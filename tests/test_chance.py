"""Tests of the chance constraint object and of constraint_fn: equal to safety.chance_constraint and safety.verify
(3.7), with a finite, correct gradient in u."""

from statistics import NormalDist

import numpy as np
import pytest
import torch

from safelearn.barriers import BarrierSet, HalfSpaceBarrier
from safelearn.chance import ChanceConstraint, constraint_fn
from safelearn.ecbf import true_cbc
from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel
from safelearn.safety import (
    CBCForm,
    cbc_form,
    cbc_forms,
    cbc_moments,
    chance_constraint,
    confidence_factor,
    verify,
)

DT = torch.float64


def _random_form(b: int, m: int, seed: int = 0) -> CBCForm:
    """A hand-made form with Q = LLᵀ of full rank and the last row failed (NaN, ok False)."""
    gen = torch.Generator().manual_seed(seed)
    c = torch.randn(b, 1 + m, generator=gen, dtype=DT)
    L = torch.randn(b, 1 + m, 1 + m, generator=gen, dtype=DT)
    ok = torch.ones(b, dtype=torch.bool)
    c[-1], L[-1], ok[-1] = float("nan"), float("nan"), False
    return CBCForm(c=c, Q=L @ L.mT, L=L, ok=ok)


def _data() -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    X = torch.stack(
        [
            -1.1 + 1.1 * torch.rand(40, generator=gen, dtype=DT),
            0.12 * torch.rand(40, generator=gen, dtype=DT) - 0.06,
        ],
        1,
    )
    return X, 2 * torch.rand(40, 1, generator=gen, dtype=DT) - 1


def _fitted_gp(iterations: int = 0) -> MatrixVariateGP:
    X, U = _data()
    return MatrixVariateGP(n=2, m=1, iterations=iterations).fit(X, U, MountainCarEnv().xdot(X, U))


def _gp_form() -> tuple[CBCForm, torch.Tensor]:
    X, U = _data()
    return cbc_form(_fitted_gp(), MountainCarEnv().barriers[0], X[:8]), U[:8]


@pytest.mark.parametrize("bound", ["cantelli", "gaussian"])
def test_equals_chance_constraint(bound: str) -> None:
    form = _random_form(6, 2)
    u = torch.randn(6, 2, generator=torch.Generator().manual_seed(1), dtype=DT)
    value = constraint_fn(form, p=0.9, zeta=0.1, bound=bound)(u)
    expected = chance_constraint(form, u, p=0.9, zeta=0.1, bound=bound)
    assert torch.allclose(value[:-1], expected[:-1], rtol=0, atol=1e-12)
    assert torch.isinf(value[-1]) and torch.isinf(expected[-1])


def test_equals_chance_constraint_on_a_gp_and_the_oracle() -> None:
    form, u = _gp_form()
    assert torch.allclose(
        constraint_fn(form, 0.95, 0.01)(u), chance_constraint(form, u, 0.95, 0.01), rtol=0, atol=1e-12
    )
    env = PendulumEnv()
    x = torch.tensor([[0.1, 0.2], [-0.3, 0.5]], dtype=DT)
    oracle = cbc_form(OracleModel(env), env.barriers[0], x)
    u = torch.tensor([[0.5], [-1.0]], dtype=DT)
    assert torch.allclose(
        constraint_fn(oracle, 0.95, 0.1)(u), chance_constraint(oracle, u, 0.95, 0.1), rtol=0, atol=1e-12
    )


def test_gradient_matches_finite_differences() -> None:
    form = _random_form(5, 2, seed=2)
    fn = constraint_fn(form, p=0.95, zeta=0.2)
    u = torch.randn(5, 2, generator=torch.Generator().manual_seed(3), dtype=DT).requires_grad_()
    fn(u)[:-1].sum().backward()
    h = 1e-6
    for j in range(2):
        e = torch.zeros(5, 2, dtype=DT)
        e[:, j] = h
        with torch.no_grad():
            fd = (fn(u + e) - fn(u - e))[:-1] / (2 * h)
        assert torch.allclose(u.grad[:-1, j], fd, rtol=1e-6, atol=1e-8)
    assert torch.equal(u.grad[-1], torch.zeros(2, dtype=DT))  # the failed row: +inf, no gradient


def test_gradient_is_finite_where_chance_constraint_is_not() -> None:
    """Under the oracle (L = 0) c = ζ − cᵀū, so ∂c/∂u = −c[1:]; √ of a zero variance gives NaN in safety."""
    env = MountainCarEnv()
    x = torch.tensor([[-0.7, 0.01], [-0.5, -0.02]], dtype=DT)
    form = cbc_form(OracleModel(env), env.barriers[0], x)
    u = torch.tensor([[0.3], [-0.8]], dtype=DT, requires_grad=True)
    constraint_fn(form, 0.95, 0.1)(u).sum().backward()
    assert torch.allclose(u.grad, -form.c[:, 1:], rtol=0, atol=1e-15)
    u2 = u.detach().clone().requires_grad_()
    chance_constraint(form, u2, 0.95, 0.1).sum().backward()
    assert torch.isnan(u2.grad).all()  # why constraint_fn exists


def test_failed_rows_and_non_finite_actions_fail_safe() -> None:
    form = _random_form(4, 1)
    u = torch.tensor([[0.1], [float("nan")], [0.3], [0.4]], dtype=DT, requires_grad=True)
    value = constraint_fn(form, 0.9, 0.0)(u)
    assert torch.isinf(value[1]) and torch.isinf(value[3]) and value[1] > 0 and value[3] > 0
    value[torch.isfinite(value)].sum().backward()
    assert torch.isfinite(u.grad).all()
    assert u.grad[1, 0] == 0 and u.grad[3, 0] == 0 and u.grad[0, 0] != 0


def test_one_state_broadcasts_against_many_actions() -> None:
    form = _random_form(2, 1)
    one = CBCForm(*(t[:1] for t in form))
    u = torch.linspace(-1, 1, 7, dtype=DT)[:, None]
    assert torch.allclose(
        constraint_fn(one, 0.9, 0.1)(u), chance_constraint(one, u, 0.9, 0.1), rtol=0, atol=1e-12
    )


def test_bad_arguments() -> None:
    form = _random_form(3, 1)
    fn = constraint_fn(form, 0.9, 0.1)
    with pytest.raises(ValueError, match="u must have shape"):
        fn(torch.zeros(2, 1, dtype=DT))
    with pytest.raises(ValueError, match="u must have shape"):
        fn(torch.zeros(3, 2, dtype=DT))
    with pytest.raises(ValueError, match="zeta"):
        constraint_fn(form, 0.9, -0.1)
    with pytest.raises(ValueError, match="p must be"):
        constraint_fn(form, 1.0, 0.1)
    with pytest.raises(ValueError, match="form must have"):
        constraint_fn(CBCForm(form.c[0], form.Q, form.L, form.ok), 0.9, 0.1)


@pytest.mark.parametrize("bound", ["cantelli", "gaussian"])
def test_the_object_is_the_functions_with_its_p_zeta_and_bound(bound: str) -> None:
    env = MountainCarEnv()
    model = OracleModel(env)
    gen = torch.Generator().manual_seed(2)
    x = torch.tensor([-0.9, -0.06], dtype=DT) + torch.rand(50, 2, generator=gen, dtype=DT) * torch.tensor(
        [0.5, 0.1]
    )
    u = 2 * torch.rand(50, 1, generator=gen, dtype=DT) - 1
    constraint = ChanceConstraint(0.9, 0.05, bound)
    assert constraint.kappa() == confidence_factor(0.9, bound)
    check, expected = (
        constraint.verify(model, env.barriers[0], x, u),
        verify(model, env.barriers[0], x, u, 0.9, 0.05, bound),
    )
    assert torch.equal(check.admit, expected.admit) and torch.equal(check.c, expected.c)
    assert 0 < int(check.admit.sum()) < 50  # both outcomes occur
    values = constraint.values(model, env.barriers[0], x, u)
    form = constraint.form(model, env.barriers[0], x)
    assert torch.allclose(values, chance_constraint(form.barrier(0), u, 0.9, 0.05, bound), rtol=0, atol=1e-12)
    assert torch.equal(values < 0, check.admit)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((1.5, 0.1), "p must be"),
        ((0.9, -0.1), "zeta"),
        ((0.9, float("inf")), "zeta"),
        ((0.9, 0.1, "chebyshev"), "allowed: cantelli, gaussian"),
        ((0.3, 0.1, "gaussian"), "allowed: p > 0.5"),
    ],
)
def test_the_object_refuses_what_the_thesis_does_not_allow(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ChanceConstraint(*args)


def _surrogate_return(policy, x0: float, lam: float, gamma: float = 0.99) -> tuple[float, bool, int]:
    """Discounted return of r − λ·c (3.13, literal) of a state feedback on Gym's Mountain Car, c under the oracle
    (p = 0.95, ζ = 0.1, the thesis's Experiment 2-3 values); also whether it reached the goal, and at how many
    steps c ≥ 0 (the chance constraint violated)."""
    env = MountainCarEnv(integrator="semi_implicit")
    obs, _ = env.reset(options={"state": np.array([x0, 0.0])})
    states, actions, rewards, goal = [], [], [], False
    for _ in range(999):
        u = policy(obs)
        states.append(obs.copy())
        actions.append([u])
        obs, reward, terminated, _, info = env.step(np.array([u]))
        rewards.append(reward)
        if terminated:
            goal = bool(info["goal"])
            break
    X, U = torch.tensor(np.array(states), dtype=DT), torch.tensor(actions, dtype=DT)
    c = constraint_fn(cbc_form(OracleModel(env), env.barriers[0], X), 0.95, 0.1)(U)
    discount = gamma ** torch.arange(len(c), dtype=DT)
    surrogate = torch.tensor(rewards, dtype=DT) - lam * c
    return float((discount * surrogate).sum()), goal, int((c >= 0).sum())


def test_the_surrogate_prefers_the_safe_goal_reaching_policy_to_standing_still() -> None:
    """Experiment 2-3's constrained goal is not ruled out by its objective: the safe feedback of
    tests/envs/test_envs.py violates the chance constraint at few steps and by little, and its surrogate return at
    λ = 0.05 beats that of standing still (which collects the literal penalty's bonus −λ·c > 0 for 999 steps)."""
    safe = lambda x: 1.0 if (x[1] > 0 or x[0] < -0.65) else -1.0  # noqa: E731
    still = lambda x: 0.0  # noqa: E731
    for x0 in (-0.6, -0.5, -0.4):
        ret_safe, goal, violations = _surrogate_return(safe, x0, lam=0.05)
        ret_still, stayed, _ = _surrogate_return(still, x0, lam=0.05)
        assert goal and not stayed
        assert violations <= 16  # of 67-80 steps to the goal (c ≤ 0.1 there)
        assert ret_safe > ret_still + 30  # ≈ 41-47 against ≈ 0.9


# ---- several barriers: the joint constraint -------------------------------------------------------------


class _Belief(OracleModel):
    """A fixed matrix normal belief F ~ MN(M, A, B) at every state (the oracle's n, m; relative degree 1 only)."""

    def __init__(self, env, M: torch.Tensor, A: torch.Tensor, B: torch.Tensor) -> None:
        super().__init__(env)
        self.M0, self.A0, self.B0 = M, A, B

    def posterior(self, x):
        b = x.shape[0]
        return type(super().posterior(x))(self.M0.expand(b, -1, -1), self.B0.expand(b, -1, -1), self.A0)


def _two_barriers() -> BarrierSet:
    """Two first-order barriers on the two state coordinates of a 2-state system: h_j = x_j + 1."""
    return BarrierSet(
        {
            "first": HalfSpaceBarrier((1.0, 0.0), -1.0, k_alpha=(1.0,), relative_degree=1),
            "second": HalfSpaceBarrier((0.0, 1.0), -1.0, k_alpha=(1.0,), relative_degree=1),
        }
    )


@pytest.mark.parametrize("correlation", [0.0, 0.9])
def test_the_joint_constraint_bounds_the_chance_that_any_barrier_fails_by_monte_carlo(
    correlation: float,
) -> None:
    """CBC⁽¹⁾_j = a_jᵀFū + h_j is Gaussian, so with bound="gaussian" each barrier's cone is exact. A pair whose
    every barrier sits at κ* σ_j above ζ, with Φ⁻¹(p) < κ* < Φ⁻¹(p_2), passes each barrier's own test at p
    fails jointly more often than 1 − p when the conditions are independent (Monte Carlo draws of F): the joint
    rule rejects it. At κ_2 it is admitted, and the drawn joint failure rate is below 1 − p, whatever the
    correlation of the conditions."""
    p, zeta = 0.9, 0.1
    constraint = ChanceConstraint(p, zeta, "gaussian")
    barriers, x = _two_barriers(), torch.zeros(1, 2, dtype=DT)  # h_j(x) = 1
    A = torch.tensor([[1.0, correlation], [correlation, 1.0]], dtype=DT)
    B = torch.tensor([[0.04, 0.0], [0.0, 0.0]], dtype=DT)  # σ_j = 0.2 at u = 0
    kappa1, kappa2 = constraint.kappa(1), constraint.kappa(2)
    assert kappa2 == pytest.approx(NormalDist().inv_cdf(1 - (1 - p) / 2))
    draws = (
        torch.randn(400_000, 2, generator=torch.Generator().manual_seed(0), dtype=DT)
        @ torch.linalg.cholesky(A).T
    )
    for kappa, admitted in (((kappa1 + kappa2) / 2, False), (kappa2 + 0.02, True)):
        drift = zeta + kappa * 0.2 - 1.0  # E[CBC_j] = f_j + h_j = ζ + κσ
        M = torch.tensor([[drift, 0.0], [drift, 0.0]], dtype=DT)
        model, u = _Belief(MountainCarEnv(), M, A, B), torch.zeros(1, 1, dtype=DT)
        check = constraint.verify(model, barriers, x, u)
        assert bool(check.admit[0]) == admitted
        alone = [verify(model, b, x, u, p, zeta, "gaussian").admit.item() for b in barriers]
        assert alone == [True, True]  # each barrier's own test at p admits both pairs
        cbc = drift + 1.0 + 0.2 * draws  # (draws, 2) CBC_j = f_j + 0.2 z_j + h_j
        joint_failure = float((cbc <= zeta).any(-1).double().mean())
        if admitted or correlation == 0.0:  # correlated conditions fail together: Boole is conservative there
            assert (joint_failure <= 1 - p) == admitted, joint_failure


def test_each_barrier_is_its_own_cone_at_p_j_and_the_joint_value_is_their_maximum() -> None:
    env = MountainCarEnv()
    barriers = BarrierSet(
        {"left": env.barriers["left"], "right": HalfSpaceBarrier((-1.0, 0.0), -0.5, k_alpha=(1.0, 2.0))}
    )
    gen = torch.Generator().manual_seed(4)
    x = torch.stack(
        [
            -1.1 + 1.5 * torch.rand(60, generator=gen, dtype=DT),
            0.1 * torch.rand(60, generator=gen, dtype=DT) - 0.05,
        ],
        1,
    )
    u = 2 * torch.rand(60, 1, generator=gen, dtype=DT) - 1
    model = _fitted_gp()
    constraint = ChanceConstraint(0.95, 0.1)
    check = constraint.verify(model, barriers, x, u)
    p2 = 1 - 0.05 / 2
    for j, barrier in enumerate(barriers):
        alone = verify(model, barrier, x, u, p2, 0.1)
        torch.testing.assert_close(check.each[:, j], alone.c, rtol=0, atol=0)
    torch.testing.assert_close(check.c, check.each.max(-1).values, rtol=0, atol=0)
    assert torch.equal(check.admit, (check.each < 0).all(-1))
    assert 0 < int(check.admit.sum()) < 60 and set(check.binding[~check.admit].tolist()) == {0, 1}
    values = constraint.values(model, barriers, x, u)
    torch.testing.assert_close(values, check.c, rtol=0, atol=1e-12)  # the differentiable path agrees


def test_the_forms_of_a_set_are_each_barriers_own_form_from_one_model_call() -> None:
    env = MountainCarEnv()
    barriers = BarrierSet(
        [env.barriers["left"], HalfSpaceBarrier((0.0, 1.0), 0.05, k_alpha=(2.0,), relative_degree=1)],
        names=["left", "slow"],
    )
    model = _fitted_gp()
    calls = []
    jet = model.jet
    model.jet = lambda x: calls.append(len(x)) or jet(x)
    x = torch.tensor([[-0.7, 0.02], [-0.5, -0.03], [-0.9, 0.0]], dtype=DT)
    forms = cbc_forms(model, barriers, x)
    assert calls == [3] and forms.c.shape == (3, 2, 2) and forms.L.shape == (3, 2, 2, 2)
    del model.jet
    for j, barrier in enumerate(barriers):
        alone = cbc_form(model, barrier, x)
        torch.testing.assert_close(forms.barrier(j).c, alone.c, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(forms.barrier(j).Q, alone.Q, rtol=1e-10, atol=1e-14)


def test_p_each_is_booles_split_and_exactly_p_for_one_barrier() -> None:
    constraint = ChanceConstraint(0.95, 0.1)
    assert constraint.p_each(1) == 0.95 and constraint.kappa() == confidence_factor(0.95)
    assert constraint.p_each(4) == pytest.approx(1 - 0.05 / 4)
    assert constraint.kappa(4) == confidence_factor(1 - 0.05 / 4) > constraint.kappa()
    with pytest.raises(ValueError, match="J=0"):
        constraint.p_each(0)


def _track() -> tuple[MountainCarEnv, BarrierSet]:
    """Mountain Car with both ends of a track (relative degree 2): h_left = x_1 + 0.8, h_right = 0.5 − x_1."""
    env = MountainCarEnv()
    right = HalfSpaceBarrier((-1.0, 0.0), -0.5, k_alpha=(1.0, 2.0))
    return env, BarrierSet({"left": env.barriers["left"], "right": right})


def test_each_single_pair_is_judged_by_its_worst_barrier_which_binding_names():
    """Under the oracle (no uncertainty) c_j = ζ − CBC_j with the exact CBC of each barrier (`true_cbc`), so the
    joint c of one state-action pair is max_j (ζ − CBC_j) and the binding barrier is its argmax; asked pair by
    pair (batch 1) as an exploration step does, near either end of the track."""
    env, barriers = _track()
    model, constraint = OracleModel(env), ChanceConstraint(0.95, 0.1)
    x = torch.tensor([[-0.75, -0.05], [0.45, 0.05], [-0.7, 0.04], [0.4, -0.03]], dtype=DT)
    u = torch.tensor([[-1.0], [1.0], [0.5], [-0.2]], dtype=DT)
    exact = torch.stack([true_cbc(b, env.drift, env.gain, x, u) for b in barriers], dim=-1)  # (4, J)
    expected = 0.1 - exact
    binds = expected.argmax(-1)
    assert binds.tolist() == [0, 1, 0, 1]
    for i in range(4):
        check = constraint.verify(model, barriers, x[i], u[i])
        torch.testing.assert_close(check.each[0], expected[i], rtol=0, atol=1e-10)
        torch.testing.assert_close(check.c[0], expected[i].max(), rtol=0, atol=1e-10)
        assert int(check.binding[0]) == int(binds[i])
        value = constraint.values(model, barriers, x[i : i + 1], u[i : i + 1])
        torch.testing.assert_close(value[0], expected[i].max(), rtol=0, atol=1e-10)


def test_a_pair_exactly_on_the_joint_boundary_is_rejected():
    """Admit iff c < 0 (3.7): under the oracle with ζ equal to the smaller exact CBC_j, c = ζ − min_j CBC_j = 0 and the
    pair is rejected (it does not satisfy CBC_j > ζ for every j); a hair below, it is admitted."""
    env, barriers = _track()
    model, x, u = OracleModel(env), torch.tensor([[0.3, 0.02]], dtype=DT), torch.tensor([[0.4]], dtype=DT)
    zeta = min(float(cbc_moments(model, b, x, u)[0][0]) for b in barriers)  # E[CBC_j] = CBC_j (variance 0)
    assert zeta > 0
    check = ChanceConstraint(0.95, zeta).verify(model, barriers, x, u)
    assert float(check.c[0]) == 0.0 and not bool(check.admit[0])
    below = ChanceConstraint(0.95, float(np.nextafter(zeta, 0.0))).verify(model, barriers, x, u)
    assert float(below.c[0]) < 0.0 and bool(below.admit[0])


def test_n_failed_counts_the_failed_pairs_not_the_failed_barriers():
    """A NaN state or an infinite action fails every barrier's condition of that pair: each failed pair is one
    rejection, whatever J is."""
    env, barriers = _track()
    x = torch.tensor([[-0.5, 0.0], [float("nan"), 0.0], [0.0, 0.01], [0.1, 0.0]], dtype=DT)
    u = torch.tensor([[0.1], [0.2], [float("inf")], [-0.3]], dtype=DT)
    check = ChanceConstraint(0.95, 0.1).verify(OracleModel(env), barriers, x, u)
    assert torch.isinf(check.each[[1, 2]]).all() and torch.isfinite(check.each[[0, 3]]).all()
    assert check.n_failed == 2 and check.admit.tolist() == [True, False, False, True]
