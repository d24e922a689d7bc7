"""The contract of a registered system: plain functions of a system class, one check each.

`CONTRACT` lists them; tests/envs/test_contract.py runs every check on every class in `safelearn.envs.SYSTEMS`
and on systems defined inside the tests. A check builds the system with its default arguments (the
true-CBC checks also take constructor kwargs) and raises AssertionError when the contract is broken.
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Callable

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torch import Tensor
from torch.func import jacrev, vmap

from safelearn.barriers import Barrier, HalfSpaceBarrier
from safelearn.ecbf import ecbf_invariant, true_cbc
from safelearn.envs import ControlAffineEnv

System = type[ControlAffineEnv]

# check_env warnings that are expected for these envs (no render modes; a torque box that is not normalised,
# unbounded observation spaces; gymnasium.make wraps the env).
ALLOWED_WARNINGS = (
    "Not able to test alternative render modes",
    "recommend using a symmetric and normalized space",
    "observation space minimum value is -infinity",
    "observation space maximum value is infinity",
    "is different from the unwrapped version",
)


def accepts(cls: System, argument: str) -> bool:
    """Whether the system's constructor takes this keyword argument."""
    return argument in inspect.signature(cls).parameters


def integrators(cls: System) -> tuple[str, ...]:
    """The integrators a system can be built with (semi_implicit needs an `integrator` argument and positions)."""
    if accepts(cls, "integrator") and cls().positions:
        return ("euler", "semi_implicit")
    return ("euler",)


def run_random(env: gymnasium.Env, seed: int, steps: int, hold: int = 1) -> list[tuple]:
    """Roll out uniformly random actions (own seeded rng, each held `hold` steps); (obs, reward, term, info)."""
    rng = np.random.default_rng(seed + 1)
    obs, _ = env.reset(seed=seed)
    out = [(obs, 0.0, False, {})]
    action = env.action_space.low
    for t in range(steps):
        if t % hold == 0:
            action = rng.uniform(env.action_space.low, env.action_space.high)
        obs, reward, terminated, _, info = env.step(action)
        out.append((obs, reward, terminated, info))
        if terminated:
            obs, _ = env.reset()
    return out


def probe_states(
    env: ControlAffineEnv, seed: int, batch: int = 16, spread: float = 1.0
) -> tuple[Tensor, Tensor]:
    """States from a random rollout and uniform in the start box widened by spread (within the observation
    box). Returns x (batch, n) and u (batch, m) uniform in the action box.
    """
    rollout = run_random(env, seed=seed, steps=4 * batch, hold=8)
    visited = np.stack([r[0] for r in rollout[4::8]])[: batch // 2]
    low = np.maximum(env.observation_space.low, env.start_low - spread)
    high = np.minimum(env.observation_space.high, env.start_high + spread)
    rng = np.random.default_rng(seed)
    box = rng.uniform(low, high, size=(batch - len(visited), env.n))
    x = torch.as_tensor(np.concatenate((visited, box)), dtype=torch.float64)
    u = torch.as_tensor(
        rng.uniform(env.action_low, env.action_high, size=(batch, env.m)), dtype=torch.float64
    )
    return x, u


def assert_only_allowed_warnings(record: list[warnings.WarningMessage]) -> None:
    unexpected = [str(w.message) for w in record if not any(a in str(w.message) for a in ALLOWED_WARNINGS)]
    assert not unexpected, unexpected


# ---- gymnasium interface --------------------------------------------------------------------------------


def check_gymnasium_env(cls: System) -> None:
    """gymnasium's check_env passes on the class and on gymnasium.make(cls.gym_id) (with its episode limit)."""
    env = cls()
    assert isinstance(env, ControlAffineEnv)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check_env(env)
    assert_only_allowed_warnings(record)
    made = gymnasium.make(cls.gym_id)
    assert type(made.unwrapped) is cls
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        check_env(made)
    assert_only_allowed_warnings(record)
    assert made.spec is not None and made.spec.max_episode_steps == cls.max_episode_steps


def check_attributes_and_spaces(cls: System) -> None:
    env = cls()
    assert env.n >= 1 and env.m >= 1
    assert env.action_space.dtype == np.float64 and env.observation_space.dtype == np.float64
    assert env.action_low.shape == env.action_high.shape == (env.m,)
    np.testing.assert_array_equal(env.action_space.low, env.action_low)
    assert env.integrator == "euler" and env.dt > 0
    assert env.start_low.shape == env.start_high.shape == (env.n,)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float64 and obs.shape == (env.n,) and info["safe"]
    obs, _, _, _, info = env.step(env.action_space.sample())
    assert obs.dtype == np.float64 and set(info) >= {"xdot", "safe", "clipped", "action", "goal"}
    assert (
        info["xdot"].shape == (env.n,)
        and isinstance(info["safe"], bool)
        and isinstance(info["clipped"], bool)
    )


def check_same_seed_same_trajectory(cls: System) -> None:
    a = run_random(cls(), seed=7, steps=60)
    b = run_random(cls(), seed=7, steps=60)
    c = run_random(cls(), seed=8, steps=60)
    for (oa, ra, ta, ia), (ob, rb, tb, ib) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb and ta == tb
        for key in ia:
            np.testing.assert_array_equal(ia[key], ib[key])
    assert not np.array_equal(a[0][0], c[0][0])


def check_initial_states(cls: System) -> None:
    """Start states come from the start box, in order from the rng; reset(options={"state": x}) is exact."""
    env = cls()
    rng = np.random.default_rng(3)
    starts = np.stack([env.sample_initial_state(rng) for _ in range(200)])
    assert starts.dtype == np.float64 and starts.shape == (200, env.n)
    assert np.all(starts >= env.start_low) and np.all(starts <= env.start_high)
    assert all(env.observation_space.contains(s) for s in starts)
    np.testing.assert_array_equal(starts[0], np.random.default_rng(3).uniform(env.start_low, env.start_high))
    obs, _ = env.reset(options={"state": starts[5]})
    np.testing.assert_array_equal(obs, starts[5])
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"state": np.zeros(env.n + 1)})


# ---- dynamics and integrator ----------------------------------------------------------------------------


def check_batched_dynamics(cls: System) -> None:
    """drift, gain, dynamics, xdot on a batch equal their per-sample values; F(x)ū = f + g u."""
    env = cls()
    x, u = probe_states(env, seed=0)
    b = x.shape[0]
    f, g, big_f = env.drift(x), env.gain(x), env.dynamics(x)
    assert f.shape == (b, env.n) and g.shape == (b, env.n, env.m) and big_f.shape == (b, env.n, 1 + env.m)
    assert f.dtype == g.dtype == torch.float64
    for i in range(b):
        xi = x[i : i + 1]
        torch.testing.assert_close(env.drift(xi)[0], f[i], rtol=0, atol=0)
        torch.testing.assert_close(env.gain(xi)[0], g[i], rtol=0, atol=0)
    ubar = torch.cat((torch.ones(b, 1, dtype=torch.float64), u), dim=-1)
    torch.testing.assert_close(env.xdot(x, u), (big_f @ ubar.unsqueeze(-1)).squeeze(-1), rtol=0, atol=1e-15)
    torch.testing.assert_close(big_f[..., 0], f, rtol=0, atol=0)


def check_euler_finite_difference_is_control_affine(cls: System) -> None:
    env = cls()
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


def check_integrate_is_transition(cls: System) -> None:
    """transition(x, u) = integrate(x, F(x)ū) with u clipped, for every integrator; step agrees with both."""
    for integrator in integrators(cls):
        env = cls(integrator=integrator) if accepts(cls, "integrator") else cls()
        x, u = probe_states(env, seed=1)
        u = 1.5 * u  # some actions outside the box
        tr = env.transition(x, u)
        clipped_u = env.clip_action(u)
        torch.testing.assert_close(tr.action, clipped_u, rtol=0, atol=0)
        x_next, clipped = env.integrate(x, env.xdot(x, clipped_u))
        torch.testing.assert_close(tr.state, x_next, rtol=0, atol=0)
        assert torch.equal(tr.clipped, clipped) and tr.clipped.dtype == torch.bool
        if integrator == "euler":
            free = ~clipped
            torch.testing.assert_close(
                x_next[free], (x + env.dt * env.xdot(x, clipped_u))[free], rtol=0, atol=0
            )
        obs, _ = env.reset(seed=2)
        action = env.action_space.sample()
        expected = env.next_state(
            torch.as_tensor(obs)[None], torch.as_tensor(action, dtype=torch.float64)[None]
        )
        obs2, _, _, _, info = env.step(action)
        np.testing.assert_array_equal(obs2, expected[0].numpy())
        np.testing.assert_allclose(info["xdot"], (obs2 - obs) / env.dt, rtol=0, atol=1e-15)


def check_reward_and_terminal(cls: System) -> None:
    """Shapes and dtypes; terminal = task_terminal | (terminate_unsafe & unsafe), as the base defines it."""
    env = cls()
    x, u = probe_states(env, seed=2, batch=64, spread=3.0)
    b = x.shape[0]
    x_next = env.next_state(x, u)
    reward = env.reward(x, u, x_next)
    assert reward.shape == (b,) and reward.dtype == torch.float64 and torch.isfinite(reward).all()
    for value in (env.terminal(x), env.task_terminal(x), env.goal(x), env.is_safe(x)):
        assert value.shape == (b,) and value.dtype == torch.bool
    unsafe = ~env.is_safe(x)
    assert unsafe.any() and (~unsafe).any(), "the probe states should reach both sides of the barrier"
    flags = (False, True) if accepts(cls, "terminate_unsafe") else (env.terminate_unsafe,)
    for flag in flags:
        env = cls(terminate_unsafe=flag) if accepts(cls, "terminate_unsafe") else cls()
        assert env.terminate_unsafe is flag
        expected = env.task_terminal(x) | (unsafe if flag else torch.zeros_like(unsafe))
        assert torch.equal(env.terminal(x), expected)


def check_bad_input(cls: System) -> None:
    env = cls()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(env.m))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.full(env.m, np.nan))
    with pytest.raises(ValueError, match="x must be"):
        env.next_state(
            torch.zeros(3, env.n + 1, dtype=torch.float64), torch.zeros(3, env.m, dtype=torch.float64)
        )
    bad = [({"render_mode": "human"}, "render_mode")]
    bad += [
        (kwargs, match)
        for kwargs, match in (
            ({"dt": 0.0}, "dt"),
            ({"dt": -1.0}, "dt"),
            ({"dt": math.nan}, "dt"),
            ({"u_max": 0.0}, "u_max"),
            ({"integrator": "rk4"}, "integrator"),
            ({"k_alpha": (-1.0,) * env.barriers[0].relative_degree}, "Hurwitz"),
            ({"k_alpha": (1.0, 3.0, 3.0, 1.0)}, "length"),
            ({"terminate_unsafe": "no"}, "terminate_unsafe must be true or false"),  # a string is not False
        )
        if accepts(cls, next(iter(kwargs)))
    ]
    for kwargs, match in bad:
        with pytest.raises(ValueError, match=match):
            cls(**kwargs)


# ---- barrier, exact CBC and ECBF invariant set ----------------------------------------------------------


def rk4_trajectory(env: ControlAffineEnv, x0: Tensor, u: Tensor, dt: float, steps: int) -> Tensor:
    """Integrate the continuous dynamics ẋ = f + g u (constant u) with RK4: returns (steps+1, b, n)."""
    out = [x0]
    x = x0
    for _ in range(steps):
        k1 = env.xdot(x, u)
        k2 = env.xdot(x + 0.5 * dt * k1, u)
        k3 = env.xdot(x + 0.5 * dt * k2, u)
        k4 = env.xdot(x + dt * k3, u)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return torch.stack(out)


def finite_difference_derivatives(
    barrier: Barrier, env: ControlAffineEnv, x: Tensor, u: Tensor, dt: float
) -> tuple[Tensor, Tensor, Tensor]:
    """h, ḣ, ḧ at t = 0 by 5-point central differences along the RK4 trajectory through x (constant u).

    The trajectory is integrated forwards and backwards in time with 10 RK4 substeps per difference step;
    the stencils (truncation error O(dt⁴)) are
    ḣ ≈ (-h(2dt) + 8h(dt) - 8h(-dt) + h(-2dt)) / (12 dt),
    ḧ ≈ (-h(2dt) + 16h(dt) - 30h(0) + 16h(-dt) - h(-2dt)) / (12 dt²).
    """
    forward = rk4_trajectory(env, x, u, dt / 10, 20)  # x(t), t = 0, dt/10, ..., 2dt
    backward = rk4_trajectory(env, x, u, -dt / 10, 20)
    hp1, hp2 = barrier.h(forward[10]), barrier.h(forward[20])
    hm1, hm2 = barrier.h(backward[10]), barrier.h(backward[20])
    h0 = barrier.h(x)
    hdot = (-hp2 + 8 * hp1 - 8 * hm1 + hm2) / (12 * dt)
    hddot = (-hp2 + 16 * hp1 - 30 * h0 + 16 * hm1 - hm2) / (12 * dt**2)
    return h0, hdot, hddot


def check_barrier_derivatives(cls: System) -> None:
    """The system's barriers: each h, ∇h, ∇²h have the right shapes and match autograd (torch.func); safe means
    every h_j >= 0."""
    env = cls()
    for barrier in env.barriers:  # every barrier of the system's set
        x, _ = probe_states(env, seed=3)
        h, a, hess = barrier.h(x), barrier.grad(x), barrier.hess(x)
        b, n = x.shape
        assert h.shape == (b,) and a.shape == (b, n) and hess.shape == (b, n, n)
        assert h.dtype == a.dtype == hess.dtype == torch.float64
        torch.testing.assert_close(env.is_safe(x), (env.barriers.h(x) >= 0).all(-1), rtol=0, atol=0)

        def h_single(x1: Tensor, barrier: Barrier = barrier) -> Tensor:
            return barrier.h(x1.unsqueeze(0)).squeeze(0)

        torch.testing.assert_close(a, vmap(jacrev(h_single))(x), rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(hess, vmap(jacrev(jacrev(h_single)))(x), rtol=1e-12, atol=1e-14)


def check_true_cbc(cls: System, fd_step: float = 1e-3, **kwargs: object) -> None:
    """true_cbc of the system's own barrier = ḣ + k_1 h (r = 1) or ḧ + k_2 ḣ + k_1 h (r = 2) by finite
    differences along the trajectory through each state; the input term matters."""
    env = cls(**kwargs)
    for barrier in env.barriers:  # every barrier of the system's set
        r = barrier.relative_degree
        assert r in (1, 2)
        x, u = probe_states(env, seed=4)
        h, hdot, hddot = finite_difference_derivatives(barrier, env, x, u, fd_step)
        k = barrier.k_alpha
        cbc = true_cbc(barrier, env.drift, env.gain, x, u)
        assert cbc.shape == (x.shape[0],) and cbc.dtype == torch.float64
        if r == 1:
            expected = hdot + k[0] * h
            scale = (hdot.abs().max() + (k[0] * h).abs().max()).item()
        else:
            expected = hddot + k[1] * hdot + k[0] * h
            scale = (hddot.abs().max() + (k[1] * hdot).abs().max() + (k[0] * h).abs().max()).item()
            # the second derivative alone (small for Mountain Car, where k_1 h dominates the sum)
            torch.testing.assert_close(
                cbc - k[0] * h - k[1] * hdot, hddot, rtol=0, atol=1e-6 * hddot.abs().max().item()
            )
        torch.testing.assert_close(cbc, expected, rtol=0, atol=1e-8 * scale)
        assert not torch.allclose(true_cbc(barrier, env.drift, env.gain, x, torch.zeros_like(u)), cbc)


def check_true_cbc_relative_degree_one(cls: System, fd_step: float = 1e-3, **kwargs: object) -> None:
    """true_cbc of a first-order barrier across the input direction (h = cᵀ(x - x_0), c = g(x_0)e_1, so
    L_g h != 0) = the Lie derivative by hand and ḣ + k_1 h by finite differences."""
    env = cls(**kwargs)
    x, u = probe_states(env, seed=5)
    normal = env.gain(x[:1])[0, :, 0]
    normal = normal / normal.norm()
    barrier = HalfSpaceBarrier(normal.tolist(), float(normal @ x[0]), k_alpha=(0.5,), relative_degree=1)
    cbc = true_cbc(barrier, env.drift, env.gain, x, u)
    by_hand = (barrier.grad(x) * env.xdot(x, u)).sum(-1) + 0.5 * barrier.h(x)
    torch.testing.assert_close(cbc, by_hand, rtol=1e-12, atol=1e-15)
    h, hdot, _ = finite_difference_derivatives(barrier, env, x, u, fd_step)
    expected = hdot + 0.5 * h
    torch.testing.assert_close(cbc, expected, rtol=0, atol=1e-8 * expected.abs().max().item())
    assert not torch.allclose(true_cbc(barrier, env.drift, env.gain, x, torch.zeros_like(u)), cbc)


def check_ecbf_invariant(cls: System, fd_step: float = 1e-3) -> None:
    """ecbf_invariant margins: ν_0 = h and, for r = 2, ν_1 = ḣ + p_1 h with ḣ by finite differences (any u);
    the default start box lies inside the invariant set."""
    env = cls()
    for barrier in env.barriers:  # every barrier of the system's set
        x, u = probe_states(env, seed=6)
        check = ecbf_invariant(barrier, env.drift, x)
        r = barrier.relative_degree
        assert check.inside.shape == (x.shape[0],) and check.inside.dtype == torch.bool
        assert check.margins.shape == (x.shape[0], r) and check.poles.shape == (r,)
        h, hdot, _ = finite_difference_derivatives(barrier, env, x, u, fd_step)
        torch.testing.assert_close(check.margins[:, 0], h, rtol=0, atol=0)
        if r == 2:
            p1, p2 = check.poles
            if check.real_poles:
                torch.testing.assert_close(p1 + p2, barrier.k_alpha[1], rtol=1e-12, atol=0)
                torch.testing.assert_close(p1 * p2, barrier.k_alpha[0], rtol=1e-12, atol=0)
            expected = hdot + p1 * h
            torch.testing.assert_close(
                check.margins[:, 1], expected, rtol=0, atol=1e-8 * expected.abs().max().item()
            )
        if check.real_poles:
            assert torch.equal(check.inside, (check.margins >= 0).all(-1))
        else:
            assert not check.inside.any()
        # the default start box is certified: exploration starts inside the invariant set
        rng = np.random.default_rng(0)
        starts = torch.as_tensor(np.stack([env.sample_initial_state(rng) for _ in range(200)]))
        corners = torch.as_tensor(
            np.stack(np.meshgrid(*zip(env.start_low, env.start_high, strict=True), indexing="ij"), -1)
        )
        assert ecbf_invariant(
            barrier, env.drift, torch.cat((starts, corners.reshape(-1, env.n)))
        ).inside.all()


CONTRACT: tuple[Callable[[System], None], ...] = (
    check_gymnasium_env,
    check_attributes_and_spaces,
    check_same_seed_same_trajectory,
    check_initial_states,
    check_batched_dynamics,
    check_euler_finite_difference_is_control_affine,
    check_integrate_is_transition,
    check_reward_and_terminal,
    check_bad_input,
    check_barrier_derivatives,
    check_true_cbc,
    check_true_cbc_relative_degree_one,
    check_ecbf_invariant,
)
