"""Tests of safelearn.ecbf: the exact CBC against the true dynamics, the ECBF poles and invariant set."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pytest
import torch
from envs.contract import check_true_cbc, check_true_cbc_relative_degree_one, probe_states, rk4_trajectory
from torch import Tensor

from safelearn.barriers import HalfSpaceBarrier
from safelearn.ecbf import control_term, ecbf_invariant, ecbf_poles, true_cbc
from safelearn.envs import SYSTEMS, ControlAffineEnv, MountainCarEnv, PendulumEnv

# ---- true_cbc -----------------------------------------------------------------------------------------


# every registered system with its default arguments, plus the thesis's literal Mountain Car gain
CBC_SYSTEMS = [(name, {}) for name in sorted(SYSTEMS)] + [("mountain_car", {"alpha": 3.0})]
CBC_IDS = [name + "".join(f"-{k}={v}" for k, v in kwargs.items()) for name, kwargs in CBC_SYSTEMS]


@pytest.mark.parametrize(("name", "kwargs"), CBC_SYSTEMS, ids=CBC_IDS)
def test_true_cbc_of_the_system_barrier_matches_finite_difference_of_trajectory(
    name: str, kwargs: dict
) -> None:
    check_true_cbc(SYSTEMS[name], **kwargs)


@pytest.mark.parametrize(("name", "kwargs"), CBC_SYSTEMS, ids=CBC_IDS)
def test_true_cbc_r1_matches_lie_derivative_and_finite_difference(name: str, kwargs: dict) -> None:
    check_true_cbc_relative_degree_one(SYSTEMS[name], **kwargs)


def test_true_cbc_closed_forms() -> None:
    """CBC⁽²⁾ written out by hand for both systems (DESIGN §2.3 with the true F)."""
    mc = MountainCarEnv()
    x, u = probe_states(mc, seed=5, batch=6)
    x1, x2 = x[:, 0], x[:, 1]
    expected = -0.0025 * torch.cos(3 * x1) + 0.0015 * u[:, 0] + 1.0 * (x1 + 0.8) + 2.0 * x2
    torch.testing.assert_close(
        true_cbc(mc.barriers[0], mc.drift, mc.gain, x, u), expected, rtol=1e-12, atol=1e-15
    )

    pend = PendulumEnv()
    x, u = probe_states(pend, seed=6, batch=6)
    theta, omega = x[:, 0], x[:, 1]
    s, c = torch.sin(theta - math.pi / 4), torch.cos(theta - math.pi / 4)
    h = math.cos(math.pi / 8) - c
    lf_h = s * omega
    lf2_h = c * omega**2 - s * 10.0 * torch.sin(theta)
    expected = lf2_h + s * u[:, 0] + 4.0 * h + 4.0 * lf_h
    torch.testing.assert_close(
        true_cbc(pend.barriers[0], pend.drift, pend.gain, x, u), expected, rtol=1e-12, atol=1e-13
    )


def test_true_cbc_batch_is_per_sample() -> None:
    env = PendulumEnv()
    x, u = probe_states(env, seed=7, batch=5)
    cbc = true_cbc(env.barriers[0], env.drift, env.gain, x, u)
    for i in range(5):
        single = true_cbc(env.barriers[0], env.drift, env.gain, x[i : i + 1], u[i : i + 1])
        torch.testing.assert_close(single[0], cbc[i], rtol=1e-14, atol=1e-15)


def test_true_cbc_rejects_unsupported_and_inconsistent() -> None:
    env = MountainCarEnv()
    x, u = probe_states(env, seed=8, batch=3)
    third = HalfSpaceBarrier((1.0, 0.0), -0.8, (1.0, 3.0, 3.0), relative_degree=3)
    with pytest.raises(NotImplementedError, match="r = 3"):
        true_cbc(third, env.drift, env.gain, x, u)
    velocity_as_r2 = HalfSpaceBarrier((0.0, 1.0), -0.05, (1.0, 2.0), relative_degree=2)
    with pytest.raises(ValueError, match="L_g h"):
        true_cbc(velocity_as_r2, env.drift, env.gain, x, u)
    with pytest.raises(ValueError, match="batch"):
        true_cbc(env.barriers[0], env.drift, env.gain, x, u[:2])


# ---- ECBF invariant set -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("k_alpha", "poles", "real"),
    [
        ((1.0, 2.0), (1.0, 1.0), True),  # Mountain Car: (s + 1)²
        ((4.0, 4.0), (2.0, 2.0), True),  # pendulum: (s + 2)²
        ((2.0, 3.0), (2.0, 1.0), True),  # (s + 2)(s + 1): the larger pole first
        ((6.0, 5.0), (3.0, 2.0), True),
        ((2.0, 1.0), (0.5, 0.5), False),  # s² + s + 2: -0.5 ± 1.32i, both entries the real part
        ((0.5,), (0.5,), True),
    ],
)
def test_ecbf_poles(k_alpha: tuple[float, ...], poles: tuple[float, ...], real: bool) -> None:
    p, is_real = ecbf_poles(torch.tensor(k_alpha, dtype=torch.float64))
    assert is_real is real and p.dtype == torch.float64
    torch.testing.assert_close(p, torch.tensor(poles, dtype=torch.float64), rtol=1e-14, atol=1e-14)
    roots = np.roots(np.concatenate(([1.0], k_alpha[::-1])))
    np.testing.assert_allclose(sorted(-roots.real, reverse=True), p.numpy(), rtol=1e-12)
    assert bool(np.all(np.abs(roots.imag) < 1e-12)) == real


def test_ecbf_invariant_mountain_car_closed_form() -> None:
    """k = (1, 2), p_1 = 1: inside iff h = x_1 + 0.8 >= 0 and ḣ + h = x_2 + (x_1 + 0.8) >= 0."""
    env = MountainCarEnv()
    x, _ = probe_states(env, seed=9, batch=40)
    x = torch.cat(
        (x, torch.tensor([[-0.7, -0.05], [-0.7, -0.15], [-0.85, 0.1], [-0.8, 0.0]], dtype=torch.float64))
    )
    check = ecbf_invariant(env.barriers[0], env.drift, x)
    h = x[:, 0] + 0.8
    torch.testing.assert_close(check.margins, torch.stack((h, x[:, 1] + h), dim=-1), rtol=0, atol=1e-15)
    assert torch.equal(check.inside, (h >= 0) & (x[:, 1] + h >= 0))
    assert check.inside[-4:].tolist() == [True, False, False, True]  # the last one: h = ν_1 = 0
    assert check.real_poles and check.poles.tolist() == [1.0, 1.0]


def test_ecbf_invariant_pendulum_closed_form() -> None:
    """k = (4, 4), p_1 = 2: ν_1 = sin(θ - π/4) ω + 2h, h = cos(π/8) - cos(θ - π/4)."""
    env = PendulumEnv()
    x, _ = probe_states(env, seed=10, batch=40)
    x = torch.cat((x, torch.tensor([[1.3, -1.0], [1.3, 1.0], [0.7, 0.0], [0.2, 1.0]], dtype=torch.float64)))
    check = ecbf_invariant(env.barriers[0], env.drift, x)
    theta, omega = x[:, 0], x[:, 1]
    h = math.cos(math.pi / 8) - torch.cos(theta - math.pi / 4)
    nu = torch.sin(theta - math.pi / 4) * omega + 2.0 * h
    torch.testing.assert_close(check.margins, torch.stack((h, nu), dim=-1), rtol=0, atol=1e-14)
    assert torch.equal(check.inside, (h >= 0) & (nu >= 0))
    # safe but swinging fast into the sector; safe and moving away; unsafe; below the sector, rising into it
    assert check.inside[-4:].tolist() == [False, True, False, False]


def test_ecbf_invariant_relative_degree_one_is_the_safe_set() -> None:
    barrier = HalfSpaceBarrier(normal=(0.3, -1.2, 2.0), offset=0.5, k_alpha=(2.0,), relative_degree=1)
    x = (torch.rand(50, 3, generator=torch.Generator().manual_seed(11), dtype=torch.float64) * 2 - 1) * 3.0
    check = ecbf_invariant(barrier, lambda z: torch.full_like(z, 7.0), x)
    assert check.margins.shape == (50, 1) and check.poles.tolist() == [2.0] and check.real_poles
    assert torch.equal(check.inside, barrier.h(x) >= 0) and check.inside.any() and (~check.inside).any()


def worst_case_h(k_alpha: tuple[float, float], h0: Tensor, hdot0: Tensor, t: Tensor) -> Tensor:
    """h(t) of the worst case ḧ = -k_2 ḣ - k_1 h (CBC⁽²⁾ = 0) by the matrix exponential: (len(t), b)."""
    a = torch.tensor([[0.0, 1.0], [-k_alpha[0], -k_alpha[1]]], dtype=torch.float64)
    eta0 = torch.stack((h0, hdot0), dim=0)  # (2, b)
    return torch.stack([(torch.linalg.matrix_exp(a * ti) @ eta0)[0] for ti in t])


def test_ecbf_invariant_is_the_set_the_worst_case_keeps_safe() -> None:
    """For h = x_1 on ẋ_1 = x_2 (ḣ = x_2): inside iff the worst-case trajectory never has h < 0.

    Distinct poles 2 and 1: the set with the larger pole p_1 = 2 is exact; p_2 = 1 would miss safe states.
    Complex poles (k = (2, 1)): the worst case leaves C from every state, so nothing is certified.
    """
    barrier_poles = HalfSpaceBarrier((1.0, 0.0), 0.0, k_alpha=(2.0, 3.0))
    drift = lambda z: torch.stack((z[:, 1], torch.zeros_like(z[:, 0])), dim=-1)  # noqa: E731
    gen = torch.Generator().manual_seed(12)
    x = torch.stack(
        (
            torch.rand(400, generator=gen, dtype=torch.float64),
            torch.randn(400, generator=gen, dtype=torch.float64),
        ),
        dim=-1,
    )
    t = torch.linspace(0.0, 30.0, 601, dtype=torch.float64)
    safe_forever = worst_case_h((2.0, 3.0), x[:, 0], x[:, 1], t).min(0).values >= -1e-12
    check = ecbf_invariant(barrier_poles, drift, x)
    clear = check.margins[:, 1].abs() > 1e-3  # away from the boundary ν_1 = 0 (time grid resolution)
    assert torch.equal(check.inside[clear], safe_forever[clear])
    assert check.inside.any() and (~check.inside).any()
    too_small = x[:, 1] + 1.0 * x[:, 0] < 0  # the set with p_2 = 1 instead
    assert (check.inside & too_small & safe_forever).any()

    barrier_complex = HalfSpaceBarrier((1.0, 0.0), 0.0, k_alpha=(2.0, 1.0))
    check = ecbf_invariant(barrier_complex, drift, x)
    assert not check.real_poles and not check.inside.any()
    assert (worst_case_h((2.0, 1.0), x[:, 0], x[:, 1], t).min(0).values < 0).all()


def test_ecbf_invariant_fails_safe_and_rejects_bad_input() -> None:
    env = MountainCarEnv()
    x = torch.tensor([[math.nan, 0.0], [-0.5, math.nan], [-0.5, 0.0]], dtype=torch.float64)
    assert ecbf_invariant(env.barriers[0], env.drift, x).inside.tolist() == [False, False, True]
    third = HalfSpaceBarrier((1.0, 0.0), -0.8, (1.0, 3.0, 3.0), relative_degree=3)
    with pytest.raises(NotImplementedError, match="r = 3"):
        ecbf_invariant(third, env.drift, x)
    with pytest.raises(ValueError, match="x must be"):
        ecbf_invariant(env.barriers[0], env.drift, x[0])
    with pytest.raises(ValueError, match="drift"):
        ecbf_invariant(env.barriers[0], lambda z: z[:, :1], x)


def exact_cbc_closed_loop(env: ControlAffineEnv, x0: Tensor, u_ref: float, t_end: float, dt: float) -> Tensor:
    """h along the continuous-time closed loop under the exact CBC⁽²⁾ filter of the true model, m = 1.

    CBC⁽²⁾(x, u) = a + b u is affine in u; the min-norm filter (the closed-form 1-D QP, no action bound)
    keeps u_ref where a + b u_ref >= 0 and else applies u = -a/b (CBC⁽²⁾ = 0). RK4 with u held over each
    step of length dt. Returns (steps + 1, batch).
    """
    barrier, b = env.barriers[0], x0.shape[0]
    zeros = torch.zeros(b, 1, dtype=torch.float64)
    x, path = x0, [barrier.h(x0)]
    for _ in range(round(t_end / dt)):
        cbc = true_cbc(barrier, env.drift, env.gain, torch.cat((x, x)), torch.cat((zeros, zeros + 1.0)))
        a, slope = cbc[:b], cbc[b:] - cbc[:b]  # a = CBC(x, 0), slope = L_g L_f h
        assert slope.abs().min() > 1e-3  # the filter is feasible along the way
        u = torch.where(a + slope * u_ref >= 0, torch.full_like(a, u_ref), -a / slope).unsqueeze(-1)
        x = rk4_trajectory(env, x, u, dt, 1)[-1]
        path.append(barrier.h(x))
    return torch.stack(path)


class Scenario(NamedTuple):
    """Closed-loop starts: uniform in box (those inside the set), edge states inside, safe states outside."""

    box: tuple[tuple[float, float], tuple[float, float]]
    edge: tuple[tuple[float, float], ...]
    outside: tuple[tuple[float, float], ...]
    u_ref: float
    t_end: float
    dt: float


SCENARIOS = {
    # pushing left into x_1 < -0.8; edge states on ν_1 = 0 (one with h = 0); outside: fast towards the wall
    "mountain_car": Scenario(
        box=((-0.8, -0.07), (-0.5, 0.07)),
        edge=((-0.75, -0.05), (-0.8, 0.0)),
        outside=((-0.79, -0.07), (-0.78, -0.05)),
        u_ref=-1.0,
        t_end=6.0,
        dt=0.05,
    ),
    # swinging down freely (u_ref = 0) towards the sector below; edge: at rest on its boundary
    "pendulum": Scenario(
        box=((3 * math.pi / 8, -3.0), (3 * math.pi / 8 + 0.8, 0.0)),
        edge=((3 * math.pi / 8, 0.0),),
        outside=((1.3, -1.0), (1.25, -2.0)),
        u_ref=0.0,
        t_end=2.0,
        dt=0.01,
    ),
}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_exact_cbc_keeps_the_invariant_set_safe_but_not_a_fast_start_outside_it(name: str) -> None:
    """From inside {h >= 0, ḣ + p_1 h >= 0} the exactly enforced CBC⁽²⁾ keeps h >= 0; from a safe state
    outside it (h >= 0, moving fast towards the boundary) the same filter with the exact model leaves C."""
    env, scenario = SYSTEMS[name](), SCENARIOS[name]
    low, high = (torch.tensor(v, dtype=torch.float64) for v in scenario.box)
    gen = torch.Generator().manual_seed(13)
    candidates = low + (high - low) * torch.rand(400, 2, generator=gen, dtype=torch.float64)
    check = ecbf_invariant(env.barriers[0], env.drift, candidates)
    edge = torch.tensor(scenario.edge, dtype=torch.float64)
    outside = torch.tensor(scenario.outside, dtype=torch.float64)
    inside = torch.cat((candidates[check.inside][:40], edge))
    assert ecbf_invariant(env.barriers[0], env.drift, inside).inside.all()
    check = ecbf_invariant(env.barriers[0], env.drift, outside)
    assert not check.inside.any() and (check.margins[:, 0] >= 0).all()  # safe, but outside the set
    h = exact_cbc_closed_loop(env, torch.cat((inside, outside)), scenario.u_ref, scenario.t_end, scenario.dt)
    assert h[:, : len(inside)].min() >= -1e-6  # inside: safe for all time (up to the RK4 step)
    assert (h[:, len(inside) :].min(0).values < -1e-3).all()  # outside: leaves the safe set


def test_the_control_term_is_the_hand_formula_and_vanishes_where_a_quadratic_track_barrier_has_no_authority():
    """L_g L_f h: Mountain Car's is the constant power α; the pendulum's sector sin(θ − θ_c)/(m l²); for the
    quadratic track barrier h = 2.4² − x² on the cart-pole it is −2x·g_ẋ(θ), zero at x = 0."""
    from safelearn.envs.cartpole import CartPoleEnv

    mc, pend, cart = MountainCarEnv(), PendulumEnv(), CartPoleEnv()
    x = torch.tensor([[-0.7, 0.01], [-0.3, -0.02]], dtype=torch.float64)
    torch.testing.assert_close(
        control_term(mc.barriers[0], mc.drift, mc.gain, x), torch.full((2, 1), 0.0015, dtype=torch.float64)
    )
    th = torch.tensor([[2.5, 0.3], [3.3, -1.0]], dtype=torch.float64)
    expected = torch.sin(th[:, :1] - math.pi / 4)  # m = l = 1
    torch.testing.assert_close(control_term(pend.barriers[0], pend.drift, pend.gain, th), expected)

    class Quadratic(HalfSpaceBarrier):
        def h(self, x):
            return 2.4**2 - x[:, 0] ** 2

    quadratic = Quadratic((1.0, 0.0, 0.0, 0.0), 0.0, k_alpha=(1.0, 2.0))
    states = torch.tensor([[0.0, 0.5, 0.1, 0.0], [1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    term = control_term(quadratic, cart.drift, cart.gain, states)
    torch.testing.assert_close(term[:, 0], -2 * states[:, 0] * cart.gain(states)[:, 1, 0])
    assert float(term[0, 0]) == 0.0


def test_the_ecbf_check_warns_where_a_barriers_control_term_vanishes_in_the_box():
    from experiments.tasks import checks
    from safelearn.envs.cartpole import CartPoleEnv

    class Quadratic(HalfSpaceBarrier):
        def h(self, x):
            return 2.4**2 - x[:, 0] ** 2

    env = CartPoleEnv()
    quadratic = Quadratic((1.0, 0.0, 0.0, 0.0), 0.0, k_alpha=(1.0, 2.0))
    grid = checks.box_grid(np.array([-0.1, -0.1, -0.05, -0.1]), np.array([2.1, 0.1, 0.05, 0.1]))
    with pytest.warns(UserWarning, match="control term .* of barrier 'track' .* vanishes"):
        checks.control_authority(env, "track", quadratic, grid, "task.explore_low/explore_high")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the cart-pole's own half-spaces have authority everywhere in the box
        for name, barrier in zip(env.barriers.names, env.barriers, strict=True):
            checks.control_authority(env, name, barrier, grid, "task.explore_low/explore_high")


def test_the_control_term_of_a_relative_degree_one_barrier_is_grad_h_times_g():
    """r = 1: L_g h = ∇hᵀg. A velocity limit ω >= −1.5 of a pendulum with m = 2, l = 0.5 has ∇h = e_ω, so
    L_g h = 1/(m l²) = 2 everywhere; it is also the slope in u of the exact CBC⁽¹⁾, which is affine in u."""
    env = PendulumEnv(mass=2.0, length=0.5)
    limit = HalfSpaceBarrier((0.0, 1.0), -1.5, k_alpha=(2.0,), relative_degree=1)
    x = torch.tensor([[0.3, 0.2], [2.0, -1.0], [-1.0, 3.0]], dtype=torch.float64)
    term = control_term(limit, env.drift, env.gain, x)
    torch.testing.assert_close(term, torch.full((3, 1), 2.0, dtype=torch.float64), rtol=1e-14, atol=0)
    zero, one = torch.zeros(3, 1, dtype=torch.float64), torch.ones(3, 1, dtype=torch.float64)
    slope = true_cbc(limit, env.drift, env.gain, x, one) - true_cbc(limit, env.drift, env.gain, x, zero)
    torch.testing.assert_close(term[:, 0], slope, rtol=1e-12, atol=1e-12)


def test_the_authority_warning_names_the_state_where_the_control_term_vanishes():
    """On a box from the cart's centre, x ∈ [0, 2.1], the quadratic track barrier's term −2x·g_ẋ(θ) is 0 at
    x = 0 and negative elsewhere (no change of sign): the check warns and reports the smallest |term|, 0, at a
    state with x = 0, not somewhere the term is large."""
    from experiments.tasks import checks
    from safelearn.envs.cartpole import CartPoleEnv

    class Quadratic(HalfSpaceBarrier):
        def h(self, x):
            return 2.4**2 - x[:, 0] ** 2

    env = CartPoleEnv()
    quadratic = Quadratic((1.0, 0.0, 0.0, 0.0), 0.0, k_alpha=(1.0, 2.0))
    grid = checks.box_grid(np.array([0.0, -0.1, -0.05, -0.1]), np.array([2.1, 0.1, 0.05, 0.1]))
    term = control_term(quadratic, env.drift, env.gain, grid)[:, 0]
    assert float(term.max()) == 0.0 and float(term.min()) < 0.0  # vanishes at x = 0, one sign elsewhere
    with pytest.warns(UserWarning, match=r"smallest \|L_g L_f\^\(r-1\) h\| = 0 at \[0, "):
        checks.control_authority(env, "track", quadratic, grid, "task.explore_low/explore_high")


class _Unicycle:
    """ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω (v = 0.5 u₁, ω = 2 u₂): a wall y ≤ 1 has ∇hᵀg = (−0.5 sin θ, 0)."""

    m = 2

    def drift(self, x):
        return torch.zeros_like(x)

    def gain(self, x):
        zero = torch.zeros_like(x[:, 2])
        first = torch.stack((0.5 * torch.cos(x[:, 2]), 0.5 * torch.sin(x[:, 2]), zero), dim=-1)
        return torch.stack((first, torch.stack((zero, zero, zero + 2.0), dim=-1)), dim=-1)


@pytest.mark.parametrize(("theta", "warns"), [((-0.5, 0.4), True), ((-0.5, 0.5), True), ((0.1, 0.5), False)])
def test_the_authority_warning_finds_a_zero_between_the_grid_points_with_two_inputs(theta, warns):
    """The wall's term (−0.5 sin θ, 0) vanishes at θ = 0 (closed form). The grid over θ ∈ [−0.5, 0.4] misses 0,
    but u₂ acts nowhere and u₁'s entry takes both signs: the check warns. On θ ∈ [0.1, 0.5] it is −0.5 sin θ < 0
    everywhere, and it does not."""
    import warnings

    from experiments.tasks import checks

    wall = HalfSpaceBarrier((0.0, -1.0, 0.0), 1.0, k_alpha=(2.0,), relative_degree=1)
    grid = checks.box_grid(np.array([-0.1, -0.5, theta[0]]), np.array([2.1, 0.5, theta[1]]))
    assert not bool((grid[:, 2] == 0.0).any()) or theta == (-0.5, 0.5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        checks.control_authority(_Unicycle(), "upper", wall, grid, "task.explore_low/explore_high")
    assert [str(w.message).split(": ")[0] for w in caught] == (
        ["task.explore_low/explore_high"] if warns else []
    )
    if warns:
        message = str(caught[0].message)
        assert "barrier 'upper' of _Unicycle vanishes" in message
        if theta[1] == 0.4:  # no grid point at θ = 0: u₁'s entry changes sign between two
            assert (
                "its entry for u1 changes sign in the box; smallest |L_g L_f^(r-1) h| on the grid 0.025"
                in message
            )
