"""Tests of the chance constraint object and of constraint_fn: equal to safety.chance_constraint and safety.verify
(3.7), with a finite, correct gradient in u."""

import numpy as np
import pytest
import torch

from safelearn.chance import ChanceConstraint, constraint_fn
from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel
from safelearn.safety import CBCForm, cbc_form, chance_constraint, confidence_factor, verify

DT = torch.float64


def _random_form(b: int, m: int, seed: int = 0) -> CBCForm:
    """A hand-made form with Q = LLᵀ of full rank and the last row failed (NaN, ok False)."""
    gen = torch.Generator().manual_seed(seed)
    c = torch.randn(b, 1 + m, generator=gen, dtype=DT)
    L = torch.randn(b, 1 + m, 1 + m, generator=gen, dtype=DT)
    ok = torch.ones(b, dtype=torch.bool)
    c[-1], L[-1], ok[-1] = float("nan"), float("nan"), False
    return CBCForm(c=c, Q=L @ L.mT, L=L, ok=ok)


def _gp_form() -> tuple[CBCForm, torch.Tensor]:
    env = MountainCarEnv()
    gen = torch.Generator().manual_seed(0)
    X = torch.stack(
        [
            -1.1 + 1.1 * torch.rand(40, generator=gen, dtype=DT),
            0.12 * torch.rand(40, generator=gen, dtype=DT) - 0.06,
        ],
        1,
    )
    U = 2 * torch.rand(40, 1, generator=gen, dtype=DT) - 1
    model = MatrixVariateGP(n=2, m=1, iterations=0).fit(X, U, env.xdot(X, U))
    return cbc_form(model, env.barrier, X[:8]), U[:8]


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
    oracle = cbc_form(OracleModel(env), env.barrier, x)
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
    form = cbc_form(OracleModel(env), env.barrier, x)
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
    assert constraint.kappa == confidence_factor(0.9, bound)
    check, expected = (
        constraint.verify(model, env.barrier, x, u),
        verify(model, env.barrier, x, u, 0.9, 0.05, bound),
    )
    assert torch.equal(check.admit, expected.admit) and torch.equal(check.c, expected.c)
    assert 0 < int(check.admit.sum()) < 50  # both outcomes occur
    values = constraint.values(model, env.barrier, x, u)
    form = constraint.form(model, env.barrier, x)
    assert torch.allclose(values, chance_constraint(form, u, 0.9, 0.05, bound), rtol=0, atol=1e-12)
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
    c = constraint_fn(cbc_form(OracleModel(env), env.barrier, X), 0.95, 0.1)(U)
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
