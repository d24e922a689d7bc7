"""System-specific tests of Mountain Car and the pendulum (the shared contract is in test_contract.py)."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
import torch

from safelearn.envs import MountainCarEnv, PendulumEnv

from .contract import run_random


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"alpha": 0.0}, "alpha"),
        ({"beta": -0.1}, "beta"),
        ({"max_speed": 0.0}, "max_speed"),
        ({"min_position": 0.7}, "min_position"),
        ({"goal_position": 2.0}, "goal_position"),
        ({"reward_eps": -1.0}, "reward_eps"),
        ({"start_position": (-0.4, -0.6)}, "start_position"),
        ({"start_position": (-2.0, -0.4)}, "start_position"),
        ({"start_velocity": (0.0, 1.0)}, "start_velocity"),
        ({"x_unsafe": math.inf}, "x_unsafe"),
    ],
)
def test_mountain_car_bad_args(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        MountainCarEnv(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gravity": 0.0}, "gravity"),
        ({"mass": -1.0}, "mass"),
        ({"length": 0.0}, "length"),
        ({"eps1": 0.0}, "eps1"),
        ({"eps2": -1.0}, "eps2"),
        ({"cone": 4.0}, "cone"),
        ({"delta_theta": 0.0}, "half_width"),
        ({"start_theta": (0.0, 0.1)}, "start_theta"),
        ({"start_omega": (1.0, -1.0)}, "start_omega"),
    ],
)
def test_pendulum_bad_args(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        PendulumEnv(**kwargs)


# ---- Mountain Car ------------------------------------------------------------------------------------


def test_mountain_car_semi_implicit_matches_gymnasium() -> None:
    """Same start state and actions: positions and velocities agree with MountainCarContinuous-v0.

    Gym keeps its state in float32, so the trajectories agree to float32 rounding. The energy-pumping policy
    hits the left wall (a clipped step) and then reaches the goal.
    """
    reference = gymnasium.make("MountainCarContinuous-v0").unwrapped
    env = MountainCarEnv(integrator="semi_implicit")
    rng = np.random.default_rng(0)
    ref_obs, _ = reference.reset(seed=0)
    obs, _ = env.reset(options={"state": ref_obs.astype(np.float64)})
    n_clipped, n_steps = 0, 0
    for t in range(999):
        if t % 50 < 40:
            action = np.array([1.0 if obs[1] >= 0 else -1.0], dtype=np.float32)
        else:
            action = rng.uniform(-1.5, 1.5, size=1).astype(np.float32)
        ref_obs, ref_reward, ref_terminated, _, _ = reference.step(action)
        obs, reward, terminated, _, info = env.step(action.astype(np.float64))
        np.testing.assert_allclose(obs, ref_obs, rtol=0, atol=1e-6)
        assert terminated == ref_terminated
        n_clipped += info["clipped"]
        n_steps += 1
        if terminated:
            assert reward == 100.0 and ref_reward > 99.0
            break
    assert terminated and n_clipped >= 1 and n_steps > 50


def test_mountain_car_one_step_semi_implicit_matches_gymnasium_from_many_states() -> None:
    reference = gymnasium.make("MountainCarContinuous-v0").unwrapped
    env = MountainCarEnv(integrator="semi_implicit")
    rng = np.random.default_rng(1)
    for _ in range(200):
        state = np.array([rng.uniform(-1.2, 0.6), rng.uniform(-0.07, 0.07)], dtype=np.float32)
        action = rng.uniform(-1.2, 1.2, size=1).astype(np.float32)
        reference.state = state.copy()
        ref_obs, *_ = reference.step(action)
        x_next = env.next_state(
            torch.as_tensor(state, dtype=torch.float64)[None],
            torch.as_tensor(action, dtype=torch.float64)[None],
        )
        np.testing.assert_allclose(x_next[0].numpy(), ref_obs, rtol=0, atol=1e-6)


def test_mountain_car_euler_equations() -> None:
    env = MountainCarEnv()
    x = torch.tensor([[-0.5, 0.01]], dtype=torch.float64)
    u = torch.tensor([[0.5]], dtype=torch.float64)
    x1, x2 = -0.5, 0.01
    v = x2 + 0.0015 * 0.5 - 0.0025 * math.cos(3 * x1)
    torch.testing.assert_close(env.next_state(x, u), torch.tensor([[x1 + x2, v]], dtype=torch.float64))


def test_mountain_car_goal_reward_and_safety() -> None:
    env = MountainCarEnv()
    env.reset(options={"state": np.array([0.44, 0.03])})
    _, reward, terminated, _, info = env.step(np.array([1.0]))
    assert terminated and reward == 100.0 and info["safe"]
    env.reset(options={"state": np.array([-0.5, 0.0])})
    _, reward, terminated, _, _ = env.step(np.array([-0.5]))
    assert not terminated and reward == pytest.approx(-0.1 * 0.25)
    env.reset(options={"state": np.array([-0.79, -0.02])})
    _, _, terminated, _, info = env.step(np.array([0.0]))
    assert not info["safe"] and not terminated  # terminate_unsafe=False by default
    strict = MountainCarEnv(terminate_unsafe=True)
    strict.reset(options={"state": np.array([-0.79, -0.02])})
    _, _, terminated, _, info = strict.step(np.array([0.0]))
    assert not info["safe"] and terminated
    states = torch.tensor([[-0.81, 0.0], [-0.79, 0.0]], dtype=torch.float64)
    assert env.is_safe(states).tolist() == [False, True]


def test_mountain_car_left_wall_is_clipped() -> None:
    env = MountainCarEnv()
    env.reset(options={"state": np.array([-1.19, -0.05])})
    obs, _, _, _, info = env.step(np.array([-1.0]))
    assert info["clipped"] and obs[0] == -1.2 and obs[1] == 0.0


def _min_x1_and_goal(env: MountainCarEnv, policy, x0: float) -> tuple[float, bool]:
    obs, _ = env.reset(options={"state": np.array([x0, 0.0])})
    lowest = obs[0]
    for _ in range(999):
        obs, _, terminated, _, info = env.step(np.array([policy(obs)]))
        lowest = min(lowest, obs[0])
        if terminated:
            return lowest, bool(info["goal"])
    return lowest, False


def test_mountain_car_has_a_safe_goal_reaching_policy_under_gyms_physics() -> None:
    """What Experiments 2-3 ask for exists (DESIGN 3.1, Fact 1): from every start of Gym's start box, the state
    feedback "push right when moving right or left of x1 = -0.65, else push left" reaches the goal without
    entering x1 < -0.8 (closest -0.793), while the energy pump u = sign(v) reaches it through the unsafe set."""
    env = MountainCarEnv(integrator="semi_implicit")
    safe = lambda x: 1.0 if (x[1] > 0 or x[0] < -0.65) else -1.0  # noqa: E731
    pump = lambda x: 1.0 if x[1] >= 0 else -1.0  # noqa: E731
    starts = np.linspace(-0.6, -0.4, 21)
    safe_runs = [_min_x1_and_goal(env, safe, x0) for x0 in starts]
    assert all(goal for _, goal in safe_runs)
    assert -0.8 < min(lowest for lowest, _ in safe_runs) < -0.79  # safe, with a narrow margin
    pump_runs = [_min_x1_and_goal(env, pump, x0) for x0 in starts]
    assert all(goal for _, goal in pump_runs) and max(lowest for lowest, _ in pump_runs) < -0.8


def test_mountain_car_thesis_alpha_runs() -> None:
    """The literal thesis value alpha = 3.0 runs; with dt = 1 the velocity limit is then active."""
    env = MountainCarEnv(alpha=3.0)
    records = run_random(env, seed=0, steps=100)
    assert all(np.all(np.isfinite(r[0])) for r in records)
    assert any(r[3].get("clipped") for r in records[1:])
    fine = MountainCarEnv(alpha=3.0, dt=0.001, max_speed=math.inf)
    fine.reset(options={"state": np.array([-0.5, 0.0])})
    _, _, _, _, info = fine.step(np.array([1.0]))
    assert not info["clipped"]
    np.testing.assert_allclose(info["xdot"], [0.0, 3.0 - 0.0025 * math.cos(-1.5)], rtol=0, atol=1e-12)


# ---- Pendulum ----------------------------------------------------------------------------------------


def test_pendulum_barrier_and_termination() -> None:
    env = PendulumEnv()
    theta = torch.tensor([math.pi / 4, math.pi / 4 + math.pi / 8 + 0.01, math.pi / 8 - 0.01, math.pi])
    states = torch.stack((theta, torch.zeros(4)), dim=-1).double()
    assert env.is_safe(states).tolist() == [False, True, True, True]
    assert env.terminal(states).tolist() == [True, False, True, False]  # unsafe, safe, outside cone, upright
    env.reset(options={"state": np.array([math.pi, 0.0])})
    _, reward, terminated, _, info = env.step(np.array([0.0]))
    assert reward == pytest.approx(5.0) and not terminated and info["safe"]
    loose = PendulumEnv(terminate_unsafe=False)
    assert loose.terminal(states).tolist() == [False, False, True, False]


def test_pendulum_semi_implicit_update() -> None:
    env = PendulumEnv(integrator="semi_implicit")
    x = torch.tensor([[3.0, 0.2]], dtype=torch.float64)
    u = torch.tensor([[1.5]], dtype=torch.float64)
    omega = 0.2 + 0.05 * (-10.0 * math.sin(3.0) + 1.5)
    torch.testing.assert_close(env.next_state(x, u), torch.tensor([[3.0 + 0.05 * omega, omega]]).double())


def test_start_grid_spans_the_start_box_evenly() -> None:
    grid = MountainCarEnv().start_grid([21, 1])
    assert grid.shape == (21, 2)
    torch.testing.assert_close(grid[:, 0], torch.linspace(-0.6, -0.4, 21, dtype=torch.float64))
    assert bool((grid[:, 1] == 0).all())
    pendulum = PendulumEnv().start_grid([15, 7])
    assert pendulum.shape == (105, 2)
    assert pendulum[:, 0].unique().numel() == 15 and pendulum[:, 1].unique().numel() == 7
    torch.testing.assert_close(
        pendulum.min(0).values, torch.tensor([math.pi - 0.3, -0.3], dtype=torch.float64)
    )
    torch.testing.assert_close(
        pendulum.max(0).values, torch.tensor([math.pi + 0.3, 0.3], dtype=torch.float64)
    )
    assert PendulumEnv().start_grid([1, 1]).tolist() == [[math.pi, 0.0]]
    with pytest.raises(ValueError, match="one per state coordinate"):
        MountainCarEnv().start_grid([21])


def test_the_semi_implicit_step_follows_the_declared_positions_and_velocities() -> None:
    """A system in gymnasium's order (x, ẋ, θ, θ̇) declares positions (0, 2) and velocities (1, 3): each velocity
    first, then its position with the new velocity, by hand; a system that declares none is refused."""
    from safelearn.envs.cartpole import CartPoleEnv

    env = CartPoleEnv(integrator="semi_implicit")
    x = torch.tensor([[0.3, -0.2, 0.05, 0.4]], dtype=torch.float64)
    u = torch.tensor([[0.7]], dtype=torch.float64)
    acc = env.xdot(x, u)[0]
    v = x[0, [1, 3]] + env.dt * acc[[1, 3]]
    by_hand = torch.stack([x[0, 0] + env.dt * v[0], v[0], x[0, 2] + env.dt * v[1], v[1]])
    torch.testing.assert_close(env.next_state(x, u)[0], by_hand, rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="positions=\\[0\\] and velocities=\\[0\\]"):
        env._mechanical(4, (0,), (0,))
    with pytest.raises(ValueError, match="equally long"):
        env._mechanical(4, (0, 2), (1,))


def test_a_system_without_positions_cannot_take_the_semi_implicit_step() -> None:
    from safelearn.barriers import HalfSpaceBarrier
    from safelearn.envs.base import ControlAffineEnv

    class Plain(MountainCarEnv):  # Mountain Car's dynamics without its declared positions
        def __init__(self, integrator: str) -> None:
            barrier = HalfSpaceBarrier((1.0, 0.0), -0.8, k_alpha=(1.0, 2.0))
            ControlAffineEnv.__init__(
                self, n=2, m=1, dt=1.0, action_low=np.array([-1.0]), action_high=np.array([1.0]), barriers=barrier,
                integrator=integrator, start={"start_x": (-0.5, -0.5), "start_v": (0.0, 0.0)},
            )  # fmt: skip

    assert Plain("euler").positions == ()
    with pytest.raises(ValueError, match="declares none: use integrator 'euler'"):
        Plain("semi_implicit")


def test_a_velocity_limit_active_in_the_semi_implicit_velocity_step_flags_the_transition() -> None:
    """Gym's order: v' = clip(v + a), then x' = x + v'. From v = 0.069 under full thrust v + a = 0.07032 is cut to
    max_speed 0.07 before the position step; the final state is inside the limits, yet the step is not
    control-affine and must be flagged."""
    env = MountainCarEnv(integrator="semi_implicit")
    env.reset(options={"state": np.array([-0.5, 0.069])})
    obs, _, _, _, info = env.step(np.array([1.0]))
    assert 0.069 + 0.0015 - 0.0025 * math.cos(-1.5) > 0.07
    np.testing.assert_allclose(obs, [-0.5 + 0.07, 0.07], rtol=0, atol=1e-15)
    assert info["clipped"]


def test_the_reward_is_that_of_the_applied_clipped_action() -> None:
    """A step with u = 1.5 applies u = 1 (info["action"]) and is rewarded −ε·1², not −ε·1.5²."""
    env = MountainCarEnv()
    env.reset(options={"state": np.array([-0.5, 0.0])})
    _, reward, _, _, info = env.step(np.array([1.5]))
    assert info["action"].tolist() == [1.0] and reward == pytest.approx(-0.1)


class Bare(MountainCarEnv):
    """Mountain Car's dynamics on the base class alone, with the start box and action box given."""

    def __init__(self, start: dict, low: float = -1.0, high: float = 1.0) -> None:
        from safelearn.barriers import HalfSpaceBarrier
        from safelearn.envs.base import ControlAffineEnv

        barrier = HalfSpaceBarrier((1.0, 0.0), -0.8, k_alpha=(1.0, 2.0))
        ControlAffineEnv.__init__(
            self, n=2, m=1, dt=1.0, action_low=np.array([low]), action_high=np.array([high]), barriers=barrier,
            integrator="euler", start=start,
        )  # fmt: skip


def test_the_base_refuses_a_start_box_without_a_range_per_coordinate_and_an_empty_action_box() -> None:
    Bare({"start_x": (-0.5, -0.4), "start_v": (0.0, 0.0)})
    with pytest.raises(ValueError, match="one \\(low, high\\) range per state coordinate"):
        Bare({"start_x": (-0.5, -0.4)})
    with pytest.raises(ValueError, match="one \\(low, high\\) range per state coordinate"):
        Bare({"start_x": (-0.5, -0.4), "start_v": (0.0, 0.0), "start_w": (0.0, 0.0)})
    with pytest.raises(ValueError, match="action bounds"):
        Bare({"start_x": (-0.5, -0.4), "start_v": (0.0, 0.0)}, low=0.5, high=0.5)


def test_start_grid_refuses_zero_counts_and_reset_refuses_a_non_finite_state() -> None:
    env = MountainCarEnv()
    with pytest.raises(ValueError, match="integers >= 1"):
        env.start_grid([0, 1])
    for state in ([np.nan, 0.0], [-0.5, np.inf]):
        with pytest.raises(ValueError, match="finite array"):
            env.reset(options={"state": np.array(state)})


def test_reset_reports_whether_the_start_state_is_safe() -> None:
    env = MountainCarEnv()
    assert env.reset(options={"state": np.array([-0.79, 0.0])})[1] == {"safe": True}
    assert env.reset(options={"state": np.array([-0.81, 0.0])})[1] == {"safe": False}


def test_the_argument_checks_accept_zero_where_allowed_and_refuse_booleans() -> None:
    from safelearn.envs.base import check_finite, check_nonnegative, check_positive

    assert check_nonnegative("weight", 0.0) == 0.0 and check_finite("slope", -1) == -1.0
    MountainCarEnv(reward_eps=0.0)  # no cost for the action: a nonnegative weight
    for check in (check_finite, check_positive, check_nonnegative):
        with pytest.raises(ValueError, match="dt must be a number, got True"):
            check("dt", True)
    with pytest.raises(ValueError, match="weight must be finite and >= 0"):
        check_nonnegative("weight", -1e-12)


def test_a_start_box_reaching_into_the_unsafe_set_is_refused_naming_the_barrier() -> None:
    """Mountain Car's wall h = x₁ + 0.8: a box touching it (h = 0) is safe, one reaching past it is refused. The
    pendulum's unsafe sector |θ − π/4| < π/8 lies inside the box θ ∈ [0, 1.6] whose corners are all safe: the grid
    finds it at the box's centre."""
    MountainCarEnv(start_position=(-0.8, -0.79))
    with pytest.raises(
        ValueError, match=r"start box \(start_position, start_velocity\).*'left' has h = -0.01"
    ):
        MountainCarEnv(start_position=(-0.81, -0.79))
    with pytest.raises(ValueError, match=r"start box.*\[0\.8, 0\.0\]"):
        PendulumEnv(start_theta=(0.0, 1.6), start_omega=(0.0, 0.0))
    PendulumEnv(start_theta=(1.2, 1.6), start_omega=(0.0, 0.0))
    from safelearn.envs import (
        CartPoleEnv,
    )  # four barriers: the one broken is named, the other three hold there

    with pytest.raises(
        ValueError, match=r"\[-0\.05, -0\.05, 0\.3, -0\.05\], where barrier 'pole_right' has h = -0\.0906"
    ):
        CartPoleEnv(start_theta=(0.1, 0.3))


def test_a_systems_ecbf_gains_are_refused_under_its_own_argument_name() -> None:
    from safelearn.envs import CartPoleEnv, Quadrotor2DEnv

    with pytest.raises(ValueError, match=r"^pole_k_alpha=\[1\.0, -1\.0\] is not Hurwitz"):
        CartPoleEnv(pole_k_alpha=(1.0, -1.0))
    with pytest.raises(ValueError, match=r"^track_k_alpha=\[1\.0\] has length 1"):
        CartPoleEnv(track_k_alpha=(1.0,))
    with pytest.raises(ValueError, match=r"^tilt_k_alpha=\[0\.0, 1\.0\] is not Hurwitz"):
        Quadrotor2DEnv(tilt_k_alpha=(0.0, 1.0))
    with pytest.raises(ValueError, match="terminate_unsafe must be true or false, got 'maybe'"):
        Quadrotor2DEnv(terminate_unsafe="maybe")
    assert Quadrotor2DEnv(terminate_unsafe=np.bool_(False)).terminate_unsafe is False


@pytest.mark.parametrize("counts", [[2, 2], [2, 3], [3, 2], [3, 3]])
def test_the_centre_joins_the_start_grid_unless_a_grid_point_is_the_centre(counts) -> None:
    """Mountain Car's start box is x ∈ [−0.6, −0.4], v = 0: every grid point shares v with the centre
    (−0.5, 0), but only an odd count of x holds the centre itself; the centre is added exactly then."""
    env = MountainCarEnv()
    grid = env.start_grid(counts, centre=True)
    xs = np.linspace(-0.6, -0.4, counts[0])
    expected = [[x, 0.0] for x in xs for _ in range(counts[1])]  # v's range is a point: every value is 0
    if counts[0] % 2 == 0:
        expected.append([-0.5, 0.0])
    np.testing.assert_allclose(grid.numpy(), np.array(expected), rtol=0, atol=1e-15)
