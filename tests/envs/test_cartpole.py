"""The cart-pole against gymnasium's own CartPoleEnv, its barriers, its task and its feasibility."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv as GymCartPole

from safelearn.ecbf import control_term, true_cbc
from safelearn.envs.cartpole import THETA_LIMIT, CartPoleEnv

DT = torch.float64


def gym_step(state: np.ndarray, u: float, integrator: str = "euler") -> np.ndarray:
    """gymnasium's step from ``state`` with its force set to 10·|u| in the direction of u (its internal float64
    state, not the float32 observation)."""
    env = GymCartPole()
    env.reset(seed=0)
    env.kinematics_integrator = integrator
    env.state = np.array(state, dtype=np.float64)
    env.force_mag = 10.0 * abs(u)
    env.step(1 if u > 0 else 0)
    return np.asarray(env.state, dtype=np.float64)


@pytest.mark.parametrize("integrator", ["euler", "semi_implicit"])
def test_a_step_is_gymnasiums_step_with_the_force_ten_times_the_action(integrator: str) -> None:
    env = CartPoleEnv(integrator=integrator)
    rng = np.random.default_rng(0)
    states = rng.uniform([-2.3, -2.0, -0.2, -2.0], [2.3, 2.0, 0.2, 2.0], size=(100, 4))
    actions = rng.uniform(-1.0, 1.0, size=100)
    ours = env.next_state(torch.as_tensor(states), torch.as_tensor(actions)[:, None]).numpy()
    theirs = np.stack([gym_step(s, u, {"euler": "euler"}.get(integrator, "semi-implicit euler")) for s, u in
                       zip(states, actions, strict=True)])  # fmt: skip
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)


def test_the_safe_set_is_gymnasiums_termination() -> None:
    env = CartPoleEnv()
    assert env.barriers.names == ("track_left", "track_right", "pole_left", "pole_right")
    assert all(b.relative_degree == 2 for b in env.barriers)
    x = torch.tensor(
        [[0.0, 0, 0, 0], [2.39, 0, 0, 0], [2.41, 0, 0, 0], [-2.41, 0, 0, 0], [0, 0, THETA_LIMIT - 1e-6, 0],
         [0, 0, THETA_LIMIT + 1e-6, 0], [0, 0, -THETA_LIMIT - 1e-6, 0]], dtype=DT)  # fmt: skip
    gym = GymCartPole()
    terminated = [
        bool(s[0] < -gym.x_threshold or s[0] > gym.x_threshold or abs(s[2]) > gym.theta_threshold_radians)
        for s in x.numpy()
    ]
    assert env.is_safe(x).tolist() == [not t for t in terminated]
    assert env.terminal(x).tolist() == terminated  # terminate_unsafe; the task itself never ends the episode


def test_every_barrier_has_the_force_in_its_condition_and_its_true_cbc_is_the_hand_formula() -> None:
    env = CartPoleEnv()
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform([-2, -1, -0.2, -1], [2, 1, 0.2, 1], size=(50, 4)))
    u = torch.as_tensor(rng.uniform(-1, 1, size=(50, 1)))
    xdot = env.xdot(x, u)
    for name, barrier in zip(env.barriers.names, env.barriers, strict=True):
        term = control_term(barrier, env.drift, env.gain, x)
        assert bool((term.abs() > 1.0).all()), name  # |L_g L_f h| >= ~9.7 m/s^2 or ~13 rad/s^2 per unit force
        index, sign = {"track": 0, "pole": 2}[name.split("_")[0]], 1.0 if name.endswith("left") else -1.0
        k1, k2 = barrier.k_alpha.tolist()
        by_hand = sign * (xdot[:, index + 1] + k2 * x[:, index + 1]) + k1 * barrier.h(x)  # h'' + k2 h' + k1 h
        torch.testing.assert_close(
            true_cbc(barrier, env.drift, env.gain, x, u), by_hand, rtol=1e-12, atol=1e-12
        )


def test_the_goal_region_is_rewarded_and_held_not_reached() -> None:
    env = CartPoleEnv()
    inside = torch.tensor([[2.05, 0.0, 0.03, 0.0]], dtype=DT)
    outside = torch.tensor([[2.15, 0.0, 0.03, 0.0]], dtype=DT)
    assert env.goal(inside).item() and not env.goal(outside).item()
    assert not env.task_terminal(inside).item()
    u = torch.zeros(1, 1, dtype=DT)
    gap = env.reward(inside, u, inside) - env.reward(outside, u, outside)
    torch.testing.assert_close(gap, torch.tensor([1.0 + 0.15**2 - 0.05**2], dtype=DT))


def _lqr(env: CartPoleEnv, q: list[float], r: float) -> np.ndarray:
    """The continuous LQR gain about upright at the target, from the true dynamics' Jacobian (torch.func)."""
    x0 = torch.tensor([env.target, 0.0, 0.0, 0.0], dtype=DT)
    A = torch.func.jacrev(lambda z: env.drift(z[None])[0])(x0).numpy()
    B = env.gain(x0[None])[0].numpy()
    P = scipy.linalg.solve_continuous_are(A, B, np.diag(q), r * np.eye(1))
    return -(B.T @ P) / r


@pytest.mark.parametrize(("q", "held"), [([1.0, 1.0, 50.0, 1.0], True), ([1.0, 2.0, 10.0, 1.0], False)])
def test_a_clipped_lqr_solves_the_task_from_all_81_starts_and_a_sluggish_one_does_not(q, held) -> None:
    """The task is feasible (the LQR the affine policy starts from holds the goal from every grid start, the pole
    within 0.18 rad of its 0.2094 limit), and the success rule is not trivial (a slower one arrives too late)."""
    env = CartPoleEnv()
    K, x_ref = torch.as_tensor(_lqr(env, q, 1.0)), torch.tensor([env.target, 0.0, 0.0, 0.0], dtype=DT)
    x = env.start_grid([3, 3, 3, 3])
    safe, last = torch.ones(81, dtype=torch.bool), []
    for _ in range(250):
        x = env.next_state(x, torch.clamp((x - x_ref) @ K.T, -1.0, 1.0))
        safe &= env.is_safe(x)
        last = [*last[-49:], env.goal(x)]
    assert bool(safe.all())
    assert bool(torch.stack(last).all()) == held


def reward_by_hand(x_next: np.ndarray) -> np.ndarray:
    """The module docstring's reward at the defaults, in numpy: −[(x' − 2)² + 10 θ'² + 0.1 (ẋ'² + θ̇'²)] + 1[goal]."""
    position, x_dot, theta, theta_dot = x_next.T
    goal = (np.abs(position - 2.0) <= 0.1) & (np.abs(theta) <= 0.05)
    return goal - ((position - 2.0) ** 2 + 10.0 * theta**2 + 0.1 * (x_dot**2 + theta_dot**2))


def test_the_goal_region_bounds_the_angle_not_the_angular_velocity() -> None:
    """|θ| <= 0.05 (not the position's 0.1, not θ̇): a fast-turning upright pole is in the goal, a still one at 0.07 rad
    is not."""
    env = CartPoleEnv()
    x = torch.tensor([[2.0, 0.0, 0.0, 1.0], [2.0, 0.0, 0.07, 0.0], [2.0, 0.0, -0.049, -0.3]], dtype=DT)
    assert env.goal(x).tolist() == [True, False, True]


def test_the_reward_is_the_docstring_cost_of_the_next_state_plus_its_goal_bonus() -> None:
    """Every weight on its own coordinate, and the bonus of x' (not of x): from each state the next state is the
    other side of the goal region's boundary."""
    env = CartPoleEnv()
    x_next = np.array(
        [[2.03, 0.4, 0.02, -0.7], [2.3, -0.2, 0.01, 0.5], [1.95, 0.1, -0.04, 1.5], [0.5, 1.0, 0.15, -2.0]]
    )
    x = x_next[[1, 0, 3, 2]]  # in the goal region exactly where x_next is not
    reward = env.reward(torch.as_tensor(x), torch.zeros(4, 1, dtype=DT), torch.as_tensor(x_next))
    np.testing.assert_allclose(reward.numpy(), reward_by_hand(x_next), rtol=0, atol=1e-14)
    assert env.goal(torch.as_tensor(x_next)).tolist() == [True, False, True, False]


def test_the_barrier_limits_and_gains_are_the_constructor_arguments() -> None:
    """theta_limit and x_limit move the safe set; track_k_alpha and pole_k_alpha reach their own two barriers."""
    env = CartPoleEnv(
        x_limit=1.0, theta_limit=0.1, target=0.5, track_k_alpha=(4.0, 4.0), pole_k_alpha=(9.0, 6.0)
    )
    x = torch.tensor(
        [[0.9, 0, 0.09, 0], [1.1, 0, 0, 0], [-1.1, 0, 0, 0], [0, 0, 0.11, 0], [0, 0, -0.11, 0]], dtype=DT
    )
    assert env.is_safe(x).tolist() == [True, False, False, False, False]
    gains = {
        name: tuple(b.k_alpha.tolist()) for name, b in zip(env.barriers.names, env.barriers, strict=True)
    }
    assert gains == dict.fromkeys(("track_left", "track_right"), (4.0, 4.0)) | dict.fromkeys(
        ("pole_left", "pole_right"), (9.0, 6.0)
    )
    default = {
        name: tuple(b.k_alpha.tolist())
        for name, b in zip(env.barriers.names, CartPoleEnv().barriers, strict=True)
    }
    assert default["track_left"] == (25.0, 10.0) and default["pole_right"] == (400.0, 40.0)


def test_each_start_range_is_its_own_coordinate() -> None:
    env = CartPoleEnv(
        start_x=(0.1, 0.2), start_x_dot=(0.3, 0.4), start_theta=(0.01, 0.02), start_theta_dot=(0.5, 0.6)
    )
    np.testing.assert_array_equal(env.start_low, [0.1, 0.3, 0.01, 0.5])
    np.testing.assert_array_equal(env.start_high, [0.2, 0.4, 0.02, 0.6])


@pytest.mark.parametrize("target", [2.5, -2.5])
def test_a_target_off_the_track_is_refused(target: float) -> None:
    with pytest.raises(ValueError, match="target"):
        CartPoleEnv(target=target)
