"""The planar quadrotor against an independent simulator of the issue's equations, and the task's feasibility.

`simulate` is written in numpy from the issue's text alone (not from safelearn.envs.quadrotor2d): state
(x, ẋ, z, ż, θ, θ̇), thrusts T_i = (1 + u_i)·T_max/2 with u clipped to [−1, 1]², ẍ = (T₁ + T₂) sin θ / m,
z̈ = (T₁ + T₂) cos θ / m − g, θ̈ = (T₂ − T₁) L / I_yy, explicit Euler with dt = 0.02 s, Crazyflie constants.
An LQR of its own linearisation about hover at the target shows the task feasible (a gentle one holds the goal
from all 65 starts) and the tilt barrier binding (an aggressive one tilts past 0.6 rad).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.linalg
import torch

from safelearn.ecbf import control_term, true_cbc
from safelearn.envs import SYSTEMS
from safelearn.envs.quadrotor2d import Quadrotor2DEnv

MASS, ARM, INERTIA, GRAVITY, T_MAX, DT = 0.027, 0.0397, 1.4e-5, 9.81, 0.2, 0.02
TARGET = np.array([1.0, 0.0, 0.2, 0.0, 0.0, 0.0])  # hover at (x, z) = (1.0, 0.2)


def simulate(state: np.ndarray, u: np.ndarray) -> np.ndarray:
    """One explicit Euler step of the issue's equations: (b, 6), (b, 2) -> (b, 6)."""
    u = np.clip(u, -1.0, 1.0)
    t1, t2 = (1.0 + u[:, 0]) * T_MAX / 2, (1.0 + u[:, 1]) * T_MAX / 2
    _, x_dot, _, z_dot, theta, theta_dot = state.T
    x_acc = (t1 + t2) * np.sin(theta) / MASS
    z_acc = (t1 + t2) * np.cos(theta) / MASS - GRAVITY
    theta_acc = (t2 - t1) * ARM / INERTIA
    return state + DT * np.stack([x_dot, x_acc, z_dot, z_acc, theta_dot, theta_acc], axis=1)


def starts() -> np.ndarray:
    """The hover box's 64 corners and its centre: (65, 6)."""
    low = np.array([-0.1, -0.05, 0.9, -0.05, -0.05, -0.05])
    high = np.array([0.1, 0.05, 1.1, 0.05, 0.05, 0.05])
    corners = np.array(list(itertools.product(*zip(low, high, strict=True))))
    return np.vstack([corners, 0.5 * (low + high)])


def lqr(q: list[float], r: float) -> tuple[np.ndarray, np.ndarray]:
    """u = b + K(x − x_ref): the continuous-time LQR of the equations linearised about hover, b the hover input."""
    A = np.zeros((6, 6))
    A[0, 1] = A[2, 3] = A[4, 5] = 1.0
    A[1, 4] = GRAVITY  # ẍ ≈ g θ at hover
    B = np.zeros((6, 2))
    B[3] = T_MAX / (2 * MASS)
    B[5] = [-T_MAX * ARM / (2 * INERTIA), T_MAX * ARM / (2 * INERTIA)]
    P = scipy.linalg.solve_continuous_are(A, B, np.diag(q), r * np.eye(2))
    return -(B.T @ P) / r, np.full(2, MASS * GRAVITY / T_MAX - 1.0)


def fly(gain: np.ndarray, bias: np.ndarray, steps: int = 250) -> tuple[np.ndarray, np.ndarray]:
    """The clipped affine feedback on the simulator from the 65 starts: states (T+1, 65, 6), actions (T, 65, 2)."""
    state, states, actions = starts(), [starts()], []
    for _ in range(steps):
        u = np.clip(bias + (state - TARGET) @ gain.T, -1.0, 1.0)
        state = simulate(state, u)
        states.append(state)
        actions.append(u)
    return np.array(states), np.array(actions)


def held(states: np.ndarray, hold: int = 50) -> np.ndarray:
    """(65,) the issue's success rule: within 0.1 of (1.0, 0.2) and |θ| <= 0.1 over the last `hold` steps."""
    last = states[-hold:]
    near = np.hypot(last[..., 0] - 1.0, last[..., 2] - 0.2) <= 0.1
    return (near & (np.abs(last[..., 4]) <= 0.1)).all(0)


def test_registered_with_its_gymnasium_id() -> None:
    cls = SYSTEMS["quadrotor2d"]
    assert cls is Quadrotor2DEnv and cls.gym_id == "safelearn/Quadrotor2D-v0" and cls.max_episode_steps == 250
    env = cls()
    assert (env.n, env.m, env.dt, env.integrator) == (6, 2, 0.02, "euler")
    assert (env.positions, env.velocities) == ((0, 2, 4), (1, 3, 5))
    assert env.barriers.names == ("floor", "tilt_left", "tilt_right")


def test_steps_agree_with_an_independent_simulator_of_the_equations() -> None:
    """Random actions (some outside the box) from the hover box and beyond: step by step, 200 steps, no drift."""
    env = Quadrotor2DEnv(terminate_unsafe=False)
    rng = np.random.default_rng(0)
    state = rng.uniform([-1, -1, 0.5, -1, -0.4, -2], [1, 1, 1.5, 1, 0.4, 2], size=(16, 6))
    ours = torch.as_tensor(state)
    for _ in range(200):
        u = rng.uniform(-1.2, 1.2, size=(16, 2))
        state = simulate(state, u)
        ours = env.next_state(ours, torch.as_tensor(u))
        np.testing.assert_allclose(ours.numpy(), state, rtol=1e-12, atol=1e-12)
    obs, _ = env.reset(options={"state": starts()[0]})
    obs, _, _, _, info = env.step(np.array([0.5, -0.3]))
    np.testing.assert_allclose(obs, simulate(starts()[:1], np.array([[0.5, -0.3]]))[0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        info["xdot"],
        env.xdot(torch.as_tensor(starts()[:1]), torch.tensor([[0.5, -0.3]], dtype=torch.float64))[0],
    )


def test_hover_drift_and_input_gains() -> None:
    """f holds −g and the half thrust: at θ = 0 the input u_i = mg/T_max − 1 hovers; g(x) holds the thrust terms."""
    env = Quadrotor2DEnv()
    x = torch.tensor([[0.3, 0.1, 0.5, -0.2, 0.2, 0.4]], dtype=torch.float64)
    f, g = env.drift(x)[0], env.gain(x)[0]
    half = T_MAX / MASS  # both rotors at half thrust
    np.testing.assert_allclose(
        f.numpy(), [0.1, half * np.sin(0.2), -0.2, half * np.cos(0.2) - GRAVITY, 0.4, 0.0]
    )
    a, b = T_MAX / (2 * MASS), T_MAX * ARM / (2 * INERTIA)
    expected = [[0, 0], [a * np.sin(0.2)] * 2, [0, 0], [a * np.cos(0.2)] * 2, [0, 0], [-b, b]]
    np.testing.assert_allclose(g.numpy(), expected, rtol=1e-15)
    hover = torch.full((1, 2), MASS * GRAVITY / T_MAX - 1.0, dtype=torch.float64)
    level = torch.tensor([[1.0, 0.0, 0.2, 0.0, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(
        env.xdot(level, hover), torch.zeros(1, 6, dtype=torch.float64), rtol=0, atol=1e-14
    )


def test_barriers_are_of_relative_degree_two_with_authority_where_it_matters() -> None:
    """L_g h = 0 for every barrier (true_cbc checks it); L_g L_f h = a cos θ (1, 1) for the floor (the thrust) and
    ±b (−1, 1) for the tilt (the torque), never zero in the safe set."""
    env = Quadrotor2DEnv()
    rng = np.random.default_rng(1)
    x = torch.as_tensor(rng.uniform([-1, -1, 0.1, -1, -0.5, -3], [2, 1, 1.5, 1, 0.5, 3], size=(32, 6)))
    u = torch.as_tensor(rng.uniform(-1, 1, size=(32, 2)))
    a, b = T_MAX / (2 * MASS), T_MAX * ARM / (2 * INERTIA)
    floor, left, right = env.barriers
    cos = torch.cos(x[:, 4])
    torch.testing.assert_close(control_term(floor, env.drift, env.gain, x), a * cos[:, None].expand(-1, 2))
    torque = torch.tensor([[-b, b]], dtype=torch.float64).expand(32, -1)
    torch.testing.assert_close(control_term(left, env.drift, env.gain, x), torque)
    torch.testing.assert_close(control_term(right, env.drift, env.gain, x), -torque)
    for barrier in env.barriers:  # raises if L_g h != 0 (a barrier of relative degree 1)
        assert torch.isfinite(true_cbc(barrier, env.drift, env.gain, x, u)).all()
    z, theta = x[:, 2], x[:, 4]
    torch.testing.assert_close(env.barriers.h(x), torch.stack([z - 0.1, theta + 0.5, 0.5 - theta], dim=-1))


def test_start_grid_with_the_centre_is_the_65_starts() -> None:
    grid = Quadrotor2DEnv().start_grid([2] * 6, centre=True)
    np.testing.assert_array_equal(grid.numpy(), starts())
    assert Quadrotor2DEnv().start_grid([3] * 6, centre=True).shape == (3**6, 6)  # the centre is on the grid


def test_reward_and_goal_region() -> None:
    env = Quadrotor2DEnv()
    x = torch.tensor(
        [[1.0, 0.0, 0.2, 0.0, 0.0, 0.0], [1.07, 0.0, 0.27, 0.0, 0.09, 0.0], [1.0, 0.0, 0.2, 0.0, 0.11, 0.0]],
        dtype=torch.float64,
    )
    assert env.goal(x).tolist() == [True, True, False]
    reward = env.reward(x, torch.zeros(3, 2, dtype=torch.float64), x)
    torch.testing.assert_close(reward[0], torch.tensor(1.0, dtype=torch.float64))
    assert reward[1] < reward[0] and reward[2] < 0
    assert not env.task_terminal(x).any() and env.terminal(torch.tensor([[0, 0, 0.05, 0, 0, 0.0]])).all()


def test_a_gentle_lqr_holds_the_goal_from_all_65_starts_and_an_aggressive_one_tilts_past_the_limit() -> None:
    """The issue's feasibility claim on the independent simulator: a gentle LQR (Q = diag(4, 1, 0.7, 1, 1, 1),
    R = 20 I) holds the goal from every start, lowest z 0.204, |θ| <= 0.27; an aggressive one (Q = I, R = I)
    tilts past 0.6 rad."""
    states, _ = fly(*lqr([4.0, 1.0, 0.7, 1.0, 1.0, 1.0], 20.0))
    assert held(states).all()
    assert states[..., 2].min() == pytest.approx(0.205, abs=0.002) and np.abs(states[..., 4]).max() <= 0.27
    aggressive, _ = fly(*lqr([1.0] * 6, 1.0))
    assert np.abs(aggressive[..., 4]).max() > 0.6 and not held(aggressive).any()


def test_the_default_ecbf_gains_leave_the_systems_lqr_a_margin_on_every_barrier() -> None:
    """The LQR of conf/env/quadrotor2d.yaml (Q = I, R = 20 I) holds the goal from all 65 starts, and the true CBC
    of the default gains along its trajectories stays >= 6 m/s² on the floor and >= 80 rad/s² on the tilt (the
    module docstring's choice); with slower tilt poles (s + 10)² the same flight breaks the tilt condition."""
    states, actions = fly(*lqr([1.0] * 6, 20.0))
    assert held(states).all()
    env = Quadrotor2DEnv()
    x, u = torch.as_tensor(states[:-1].reshape(-1, 6)), torch.as_tensor(actions.reshape(-1, 2))
    cbc = [float(true_cbc(b, env.drift, env.gain, x, u).min()) for b in env.barriers]
    assert cbc[0] >= 6.0 and min(cbc[1:]) >= 80.0, cbc
    slow = Quadrotor2DEnv(tilt_k_alpha=(100.0, 20.0)).barriers["tilt_right"]
    assert float(true_cbc(slow, env.drift, env.gain, x, u).min()) < 0.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mass": 0.0}, "mass"),
        ({"inertia": -1.0}, "inertia"),
        ({"max_thrust": 0.0}, "max_thrust"),
        ({"tilt_limit": 2.0}, "tilt_limit"),
        ({"target": (1.0, 0.05)}, "target"),
        ({"goal_tolerance": (0.1,)}, "goal_tolerance"),
        ({"floor_k_alpha": (-1.0, 1.0)}, "Hurwitz"),
        ({"start_z": (1.1, 0.9)}, "start_z"),
    ],
)
def test_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Quadrotor2DEnv(**kwargs)


def reward_by_hand(x_next: np.ndarray, tolerance: tuple[float, float] = (0.1, 0.1)) -> np.ndarray:
    """The module docstring's reward at the default weights, in numpy: −[‖(x', z') − (1, 0.2)‖² + θ'² + 0.1 (ẋ'² + ż'²
    + θ̇'²)] + 1[‖(x', z') − (1, 0.2)‖ <= tolerance[0] and |θ'| <= tolerance[1]]."""
    position, x_dot, height, z_dot, theta, theta_dot = x_next.T
    distance = np.hypot(position - 1.0, height - 0.2)
    goal = (distance <= tolerance[0]) & (np.abs(theta) <= tolerance[1])
    return goal - (distance**2 + theta**2 + 0.1 * (x_dot**2 + z_dot**2 + theta_dot**2))


def test_the_reward_is_the_docstring_cost_of_the_next_state_plus_its_goal_bonus() -> None:
    """Every velocity weighted (θ̇ too), and the bonus of x' (not of x): from each state the next state is the other
    side of the goal region's boundary."""
    env = Quadrotor2DEnv()
    x_next = np.array(
        [[1.05, 0.3, 0.25, -0.2, 0.05, 1.5], [1.2, -0.1, 0.2, 0.1, 0.0, -0.5], [0.96, 0.0, 0.17, 0.4, -0.08, -2.0],
         [0.0, 1.0, 1.0, -1.0, 0.3, 3.0]]
    )  # fmt: skip
    x = x_next[[1, 0, 3, 2]]  # in the goal region exactly where x_next is not
    reward = env.reward(torch.as_tensor(x), torch.zeros(4, 2, dtype=torch.float64), torch.as_tensor(x_next))
    np.testing.assert_allclose(reward.numpy(), reward_by_hand(x_next), rtol=0, atol=1e-14)
    assert env.goal(torch.as_tensor(x_next)).tolist() == [True, False, True, False]


def test_the_goal_tolerance_bounds_distance_and_angle_separately_boundary_included() -> None:
    env = Quadrotor2DEnv(target=(0.5, 0.25), goal_tolerance=(0.25, 0.05))
    x = np.array(
        [[0.75, 0, 0.25, 0, 0.0, 0], [0.5, 0, 0.45, 0, 0.0, 0], [0.5, 0, 0.25, 0, 0.05, 0], [0.5, 0, 0.25, 0, 0.07, 0],
         [0.5, 0, 0.51, 0, 0.0, 0]]
    )  # fmt: skip
    assert env.goal(torch.as_tensor(x)).tolist() == [True, True, True, False, False]


def test_each_start_range_is_its_own_coordinate() -> None:
    ranges = [(0.1, 0.2), (0.3, 0.4), (0.5, 0.6), (0.7, 0.8), (0.01, 0.02), (0.03, 0.04)]
    names = ["start_x", "start_x_dot", "start_z", "start_z_dot", "start_theta", "start_theta_dot"]
    env = Quadrotor2DEnv(**dict(zip(names, ranges, strict=True)))
    np.testing.assert_array_equal(env.start_low, [low for low, _ in ranges])
    np.testing.assert_array_equal(env.start_high, [high for _, high in ranges])
