"""Contract tests for every environment in safelearn.envs.ENVS, plus system-specific checks."""

from __future__ import annotations

import importlib
import math
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import safelearn.envs
from safelearn.envs import ENVS, GYM_IDS, ControlAffineEnv, MountainCarEnv, PendulumEnv

# check_env warnings that are expected for these envs (no render modes; the pendulum's torque box is not
# normalised and its observation space is unbounded; gymnasium.make wraps the env).
ALLOWED_WARNINGS = (
    "Not able to test alternative render modes",
    "recommend using a symmetric and normalized space",
    "observation space minimum value is -infinity",
    "observation space maximum value is infinity",
    "is different from the unwrapped version",
)


def gym_id(name: str) -> str:
    cls = ENVS[name]
    (env_id,) = [i for i, (entry, _) in GYM_IDS.items() if entry == f"{cls.__module__}:{cls.__name__}"]
    return env_id


def run_random(env: gymnasium.Env, seed: int, steps: int) -> list[tuple]:
    """Roll out uniformly random actions (from their own seeded rng); returns (obs, reward, term, info)."""
    rng = np.random.default_rng(seed + 1)
    obs, _ = env.reset(seed=seed)
    out = [(obs, 0.0, False, {})]
    for _ in range(steps):
        low, high = env.action_space.low, env.action_space.high
        obs, reward, terminated, _, info = env.step(rng.uniform(low, high))
        out.append((obs, reward, terminated, info))
        if terminated:
            obs, _ = env.reset()
    return out


@pytest.fixture(params=sorted(ENVS))
def name(request: pytest.FixtureRequest) -> str:
    return request.param


def assert_only_allowed_warnings(record: list[warnings.WarningMessage]) -> None:
    unexpected = [str(w.message) for w in record if not any(a in str(w.message) for a in ALLOWED_WARNINGS)]
    assert not unexpected, unexpected


# ---- contract (every env) -----------------------------------------------------------------------------


def test_check_env_passes(name: str) -> None:
    env = ENVS[name]()
    assert isinstance(env, ControlAffineEnv)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check_env(env)
    assert_only_allowed_warnings(record)


def test_check_env_via_gymnasium_make(name: str) -> None:
    env = gymnasium.make(gym_id(name))
    assert isinstance(env.unwrapped, ENVS[name])
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check_env(env)
    assert_only_allowed_warnings(record)
    assert env.spec is not None and env.spec.max_episode_steps == GYM_IDS[gym_id(name)][1]


def test_registration_is_idempotent() -> None:
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        importlib.reload(safelearn.envs)
    assert not [w for w in record if "Overriding environment" in str(w.message)]
    assert set(GYM_IDS) == {"safelearn/MountainCar-v0", "safelearn/Pendulum-v0"}
    assert {v[1] for v in GYM_IDS.values()} == {999, 200}
    for env_id in GYM_IDS:
        assert env_id in gymnasium.registry


def test_attributes_and_spaces(name: str) -> None:
    env = ENVS[name]()
    assert (env.n, env.m) == (2, 1)
    assert env.action_space.dtype == np.float64 and env.observation_space.dtype == np.float64
    assert env.action_low.shape == env.action_high.shape == (env.m,)
    np.testing.assert_array_equal(env.action_space.low, env.action_low)
    assert env.integrator == "euler" and env.dt > 0
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float64 and obs.shape == (env.n,) and info["safe"]
    obs, _, _, _, info = env.step(env.action_space.sample())
    assert obs.dtype == np.float64 and set(info) >= {"xdot", "safe", "clipped"}
    assert (
        info["xdot"].shape == (env.n,)
        and isinstance(info["safe"], bool)
        and isinstance(info["clipped"], bool)
    )


def test_same_seed_same_trajectory(name: str) -> None:
    a = run_random(ENVS[name](), seed=7, steps=60)
    b = run_random(ENVS[name](), seed=7, steps=60)
    c = run_random(ENVS[name](), seed=8, steps=60)
    for (oa, ra, ta, ia), (ob, rb, tb, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and ta == tb
        for key in ia:
            np.testing.assert_array_equal(ia[key], ib[key])
    assert not np.array_equal(a[0][0], c[0][0])


def test_reset_to_given_state(name: str) -> None:
    env = ENVS[name]()
    start = env.sample_initial_state(np.random.default_rng(3))
    obs, _ = env.reset(options={"state": start})
    np.testing.assert_array_equal(obs, start)
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"state": np.zeros(env.n + 1)})


def test_batched_drift_gain_equal_per_sample(name: str) -> None:
    env = ENVS[name]()
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(16, env.n, generator=gen, dtype=torch.float64) * 2 - 1
    u = torch.rand(16, env.m, generator=gen, dtype=torch.float64) * 2 - 1
    f, g, big_f = env.drift(x), env.gain(x), env.dynamics(x)
    assert f.shape == (16, env.n) and g.shape == (16, env.n, env.m) and big_f.shape == (16, env.n, 1 + env.m)
    for i in range(16):
        xi = x[i : i + 1]
        torch.testing.assert_close(env.drift(xi)[0], f[i], rtol=0, atol=0)
        torch.testing.assert_close(env.gain(xi)[0], g[i], rtol=0, atol=0)
    ubar = torch.cat((torch.ones(16, 1, dtype=torch.float64), u), dim=-1)
    torch.testing.assert_close(env.xdot(x, u), (big_f @ ubar.unsqueeze(-1)).squeeze(-1), rtol=0, atol=1e-15)
    torch.testing.assert_close(big_f[..., 0], f, rtol=0, atol=0)


def test_euler_finite_difference_is_control_affine(name: str) -> None:
    env = ENVS[name]()
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    n_checked = 0
    for _ in range(300):
        action = rng.uniform(1.2 * env.action_low, 1.2 * env.action_high)  # some actions outside the box
        x = torch.as_tensor(obs).unsqueeze(0)
        obs, _, terminated, _, info = env.step(action)
        u = torch.as_tensor(np.clip(action, env.action_low, env.action_high)).unsqueeze(0)
        np.testing.assert_array_equal(info["action"], u[0].numpy())
        if not info["clipped"]:
            ubar = torch.cat((torch.ones(1, 1, dtype=torch.float64), u), dim=-1)
            expected = (env.dynamics(x) @ ubar.unsqueeze(-1))[0, :, 0].numpy()
            np.testing.assert_allclose(info["xdot"], expected, rtol=0, atol=1e-12)
            n_checked += 1
        if terminated:
            obs, _ = env.reset()
    assert n_checked > 100


def test_next_state_agrees_with_step(name: str) -> None:
    for integrator in ("euler", "semi_implicit"):
        env = ENVS[name](integrator=integrator)
        obs, _ = env.reset(seed=2)
        action = env.action_space.sample()
        x_next = env.next_state(
            torch.as_tensor(obs)[None], torch.as_tensor(action, dtype=torch.float64)[None]
        )
        obs2, _, _, _, info = env.step(action)
        np.testing.assert_array_equal(obs2, x_next[0].numpy())
        np.testing.assert_allclose(info["xdot"], (obs2 - obs) / env.dt, rtol=0, atol=1e-15)


def test_bad_step_input(name: str) -> None:
    env = ENVS[name]()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.m))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match="x must be"):
        env.next_state(
            torch.zeros(3, env.n + 1, dtype=torch.float64), torch.zeros(3, env.m, dtype=torch.float64)
        )


COMMON_BAD_ARGS = [
    ({"dt": 0.0}, "dt"),
    ({"dt": -1.0}, "dt"),
    ({"dt": math.nan}, "dt"),
    ({"u_max": 0.0}, "u_max"),
    ({"integrator": "rk4"}, "integrator"),
    ({"k_alpha": (-1.0, 2.0)}, "Hurwitz"),
    ({"k_alpha": (1.0, 2.0, 3.0)}, "length"),
    ({"render_mode": "human"}, "render_mode"),
]


@pytest.mark.parametrize(("kwargs", "match"), COMMON_BAD_ARGS)
def test_bad_constructor_args(name: str, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ENVS[name](**kwargs)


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
