"""Rollouts: the oracle reproduces the true system, samples spread as the posterior says, masks, failures."""

import math

import numpy as np
import pytest
import torch

from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.models import (
    MatrixVariateGP,
    OracleModel,
    Posterior,
    model_rollout,
    rollout_error,
    sample_dynamics,
    true_rollout,
)

DT = torch.float64


def pump(x: torch.Tensor) -> torch.Tensor:
    """Mountain Car energy pump: full throttle along the velocity (right at rest), (b, 2) -> (b, 1)."""
    return torch.where(x[:, 1:] >= 0, 1.0, -1.0).to(DT)


def swing(x: torch.Tensor) -> torch.Tensor:
    """A deterministic pendulum policy that saturates the torque box for some states, (b, 2) -> (b, 1)."""
    return (6.0 * torch.sin(3.0 * x[:, :1]) + 2.0 * x[:, 1:]).to(DT)


MC_STARTS = torch.tensor([[-1.1, -0.05], [-0.5, 0.0], [0.3, 0.06], [-0.9, 0.0], [-0.6, 0.02]], dtype=DT)
PENDULUM_STARTS = torch.tensor(
    [[math.pi - 0.2, 0.0], [math.pi + 0.3, 0.5], [2.0, -0.5], [4.0, 1.0]], dtype=DT
)
CASES = [
    pytest.param(MountainCarEnv, pump, MC_STARTS, 200, id="mountain_car"),
    pytest.param(PendulumEnv, swing, PENDULUM_STARTS, 200, id="pendulum"),
]


@pytest.mark.parametrize("integrator", ["euler", "semi_implicit"])
@pytest.mark.parametrize(("make", "policy", "x0", "horizon"), CASES)
def test_oracle_mean_rollout_reproduces_the_true_system(make, policy, x0, horizon, integrator):
    env = make(integrator=integrator)
    true = true_rollout(env, policy, x0, horizon)
    pred = model_rollout(OracleModel(env), env, policy, x0, horizon, mode="mean")
    assert true.terminated.any()  # termination is exercised
    if make is MountainCarEnv:
        assert true.clipped.any()  # the walls and the speed limit are exercised
    torch.testing.assert_close(pred.states, true.states, rtol=0, atol=1e-12)
    torch.testing.assert_close(pred.rewards, true.rewards, rtol=0, atol=1e-12)
    torch.testing.assert_close(pred.actions, true.actions, rtol=0, atol=0)
    for name in ("terminated", "alive", "clipped", "failed"):
        assert torch.equal(getattr(pred, name), getattr(true, name)), name
    assert pred.n_failed == true.n_failed == 0
    # the oracle's sampled rollout is the mean rollout: B = 0
    sampled = model_rollout(
        OracleModel(env), env, policy, x0, horizon, "sample", torch.Generator().manual_seed(0)
    )
    torch.testing.assert_close(sampled.states, pred.states, rtol=0, atol=0)


@pytest.mark.parametrize(("make", "policy", "x0", "horizon"), CASES)
def test_true_rollout_matches_stepping_the_gymnasium_env(make, policy, x0, horizon):
    env = make(integrator="semi_implicit")
    roll = true_rollout(env, policy, x0, horizon)
    for i in range(len(x0)):
        obs, _ = env.reset(options={"state": x0[i].numpy()})
        for t in range(horizon):
            action = policy(torch.as_tensor(obs)[None])[0].numpy()
            obs, reward, terminated, _, info = env.step(action)
            assert roll.alive[t, i]
            np.testing.assert_allclose(roll.states[t + 1, i].numpy(), obs, rtol=0, atol=1e-12)
            assert roll.rewards[t, i].item() == pytest.approx(reward, abs=1e-12)
            assert bool(roll.terminated[t, i]) == terminated and bool(roll.clipped[t, i]) == info["clipped"]
            if terminated:
                assert not roll.alive[t + 1 :, i].any()
                break
        else:
            assert not roll.terminated[:, i].any()


def psd(size: int, gen: torch.Generator) -> torch.Tensor:
    w = torch.randn(size, size, dtype=DT, generator=gen)
    return w @ w.T / size + 0.2 * torch.eye(size, dtype=DT)


def test_sample_dynamics_has_the_matrix_normal_moments():
    """Monte Carlo: mean M and Cov(vec F) = B ⊗ A (column stacking), per state."""
    gen = torch.Generator().manual_seed(0)
    n, c, draws = 2, 3, 60_000
    M = torch.randn(2, n, c, dtype=DT, generator=gen)
    B = torch.stack([psd(c, gen), torch.diag(torch.tensor([1.0, 0.0, 0.5], dtype=DT))])  # the 2nd is singular
    A = torch.tensor([[1.0, 0.6], [0.6, 2.0]], dtype=DT)
    post = Posterior(M.repeat_interleave(draws, 0), B.repeat_interleave(draws, 0), A)
    F = sample_dynamics(post, torch.Generator().manual_seed(1)).view(2, draws, n, c)
    for s in range(2):
        vec = F[s].mT.reshape(draws, -1)  # (draws, n·c) column stacking
        Sigma = torch.kron(B[s], A)
        se_mean = (Sigma.diagonal() / draws).sqrt()
        assert ((vec.mean(0) - M[s].mT.reshape(-1)).abs() <= 4.5 * se_mean + 1e-15).all()
        cov = torch.cov(vec.T)
        se_cov = ((Sigma.diagonal()[:, None] * Sigma.diagonal()[None, :] + Sigma**2) / draws).sqrt()
        assert ((cov - Sigma).abs() <= 4.5 * se_cov + 1e-12).all(), (s, cov - Sigma)


def test_sample_dynamics_zero_covariance_and_non_finite_rows():
    env = MountainCarEnv()
    x = MC_STARTS
    post = OracleModel(env).posterior(x)
    F = sample_dynamics(post, torch.Generator().manual_seed(0))
    assert torch.equal(F, post.M)  # B = 0 gives F = M exactly
    bad = Posterior(post.M.clone(), post.B.clone(), post.A)
    bad.M[1, 0, 0] = math.nan
    bad.B[3, 1, 1] = math.inf
    F = sample_dynamics(bad, torch.Generator().manual_seed(0))
    rows = torch.isnan(F).flatten(1).all(1)
    assert rows.tolist() == [False, True, False, True, False]
    with pytest.raises(ValueError, match=r"generator must be a torch\.Generator"):
        sample_dynamics(post, None)


@pytest.fixture(scope="module")
def small_gp():
    """A pendulum GP on 15 transitions with a non-diagonal A, so B and A are both non-trivial."""
    gen = torch.Generator().manual_seed(0)
    env = PendulumEnv()
    X = torch.tensor([2.5, -1.0], dtype=DT) + torch.tensor([1.5, 2.0], dtype=DT) * torch.rand(
        15, 2, dtype=DT, generator=gen
    )
    U = 7.5 * (2 * torch.rand(15, 1, dtype=DT, generator=gen) - 1)
    gp = MatrixVariateGP.from_hyperparameters(
        lengthscale=[0.5, 1.0],
        A=torch.tensor([[1.0, 0.6], [0.6, 2.0]], dtype=DT),
        Bbar=torch.diag(torch.tensor([4.0, 0.1], dtype=DT)),
        noise=1e-3,
        X=X,
        U=U,
        Xdot=env.xdot(X, U),
    )
    return gp, env


def test_sampled_rollouts_spread_as_the_posterior_says(small_gp):
    """One step from a fixed state and action: x_1 ~ N(x_0 + dt·Mū, dt²·(ūᵀBū)·A) (Euler, no limits)."""
    gp, env = small_gp
    draws = 40_000
    x0 = torch.tensor([[4.2, 1.0]], dtype=DT)  # at the edge of the data
    u = torch.tensor([[2.0]], dtype=DT)
    roll = model_rollout(
        gp,
        env,
        lambda x: u.expand(len(x), 1),
        x0.expand(draws, 2),
        1,
        "sample",
        torch.Generator().manual_seed(2),
    )
    x1 = roll.states[1]  # (draws, 2)
    post = gp.posterior(x0)
    ubar = torch.tensor([1.0, 2.0], dtype=DT)
    mean = x0[0] + env.dt * post.M[0] @ ubar
    cov = env.dt**2 * float(ubar @ post.B[0] @ ubar) * post.A
    assert (
        0.1 < float(ubar @ post.B[0] @ ubar) < 0.5 * 4.4
    )  # the data shrink a real spread (prior ūᵀB̄ū = 4.4)
    se_mean = (cov.diagonal() / draws).sqrt()
    assert ((x1.mean(0) - mean).abs() <= 4.5 * se_mean).all()
    se_cov = ((cov.diagonal()[:, None] * cov.diagonal()[None, :] + cov**2) / draws).sqrt()
    assert ((torch.cov(x1.T) - cov).abs() <= 4.5 * se_cov).all(), (torch.cov(x1.T), cov)
    assert roll.alive.all() and roll.n_failed == 0


def test_alive_mask_freezes_terminated_rollouts():
    env = MountainCarEnv()
    x0 = torch.tensor([[0.44, 0.05], [-0.5, 0.0], [0.40, 0.07]], dtype=DT)  # 0 and 2 reach the goal early
    for roll in (true_rollout(env, pump, x0, 30), model_rollout(OracleModel(env), env, pump, x0, 30)):
        assert roll.terminated[0, 0] and roll.terminated.sum(0).tolist()[0] == 1
        end = [
            int(roll.terminated[:, i].nonzero()[0]) if roll.terminated[:, i].any() else None for i in range(3)
        ]
        assert end[0] == 0 and end[1] is None and end[2] is not None
        for i in (0, 2):
            t = end[i]
            assert roll.alive[: t + 1, i].all() and not roll.alive[t + 1 :, i].any()
            assert (roll.states[t + 1 :, i] == roll.states[t + 1, i]).all()  # frozen at the terminal state
            assert (roll.rewards[t + 1 :, i] == 0).all() and (roll.actions[t + 1 :, i] == 0).all()
            assert roll.rewards[t, i] == 100.0
        assert roll.alive[:, 1].all() and not roll.terminated[:, 1].any()


class CountingOracle(OracleModel):
    """The oracle, with NaN dynamics for x_1 > nan_above, counting posterior calls and their batch sizes."""

    def __init__(self, env, nan_above: float = math.inf) -> None:
        super().__init__(env)
        self.nan_above, self.batch_sizes = nan_above, []

    def posterior(self, x):
        self.batch_sizes.append(len(x))
        post = super().posterior(x)
        post.M[x[:, 0] > self.nan_above] = math.nan
        return post


def test_non_finite_model_output_fails_safe_and_posterior_is_called_once_per_step():
    env = MountainCarEnv()
    x0 = torch.tensor([[-0.5, 0.0], [0.3, 0.06], [0.44, 0.05], [-0.2, 0.03]], dtype=DT)
    model = CountingOracle(env, nan_above=0.35)
    roll = model_rollout(model, env, pump, x0, 50)
    assert roll.failed.tolist() == [False, True, True, True] and roll.n_failed == 3
    assert torch.isfinite(roll.states).all()
    for i in (1, 2, 3):
        t = int((~roll.alive[:, i]).nonzero()[0])  # the failing step is not alive
        assert roll.states[t + 1, i][0] > 0.35 and not roll.alive[t:, i].any()
        assert (roll.states[t + 1 :, i] == roll.states[t, i]).all()
    running = [4] + [int((roll.alive[t - 1] & ~roll.terminated[t - 1]).sum()) for t in range(1, 50)]
    assert model.batch_sizes == [r for r in running if r > 0]  # one call per step, for the running rollouts
    assert math.isinf(rollout_error(model, env, pump, x0, steps=20))


def test_rollout_error_is_zero_for_the_oracle_and_positive_for_a_poor_gp():
    env = MountainCarEnv()
    gen = torch.Generator().manual_seed(0)
    x0 = torch.tensor([-1.0, -0.05], dtype=DT) + torch.tensor([1.2, 0.1], dtype=DT) * torch.rand(
        32, 2, dtype=DT, generator=gen
    )
    assert rollout_error(OracleModel(env), env, pump, x0, steps=20) <= 1e-12

    def gp_on(k: int, iterations: int) -> MatrixVariateGP:
        X = torch.tensor([-1.2, -0.07], dtype=DT) + torch.tensor([1.8, 0.14], dtype=DT) * torch.rand(
            k, 2, dtype=DT, generator=gen
        )
        U = 2 * torch.rand(k, 1, dtype=DT, generator=gen) - 1
        return MatrixVariateGP(2, 1, iterations=iterations).fit(X, U, env.xdot(X, U))

    poor, good = rollout_error(gp_on(4, 0), env, pump, x0), rollout_error(gp_on(200, 50), env, pump, x0)
    print(f"\nMountain Car rollout error over 20 steps: GP(4 points) {poor:.3g}, GP(200 points) {good:.3g}")
    assert poor > 1e-3 and poor > 10 * good > 0


def test_seeded_rollouts_are_deterministic(small_gp):
    gp, env = small_gp
    x0 = PENDULUM_STARTS

    def run(seed: int):
        policy_gen = torch.Generator().manual_seed(100 + seed)

        def noisy(x):  # a stochastic policy with its own generator
            return swing(x) + torch.randn(len(x), 1, dtype=DT, generator=policy_gen)

        return model_rollout(gp, env, noisy, x0, 40, "sample", torch.Generator().manual_seed(seed))

    a, b, c = run(0), run(0), run(1)
    for field in ("states", "actions", "rewards", "alive"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field
    assert not torch.equal(a.states, c.states)


class ThreeStates:
    """Dynamics of the wrong size for the bundled envs."""

    n, m = 3, 1

    def drift(self, x):
        return x

    def gain(self, x):
        return x[:, :, None]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(mode="median"), r"mode must be one of \('mean', 'sample'\); got 'median'"),
        (dict(mode="sample"), "mode='sample' needs a torch.Generator"),
        (dict(x0=torch.zeros(3, dtype=DT)), r"x0 must be a finite \(batch, 2\) tensor"),
        (dict(x0=torch.full((2, 2), math.nan, dtype=DT)), r"x0 must be a finite \(batch, 2\) tensor"),
        (dict(horizon=-1), "horizon must be an int >= 0"),
        (
            dict(policy=lambda x: torch.zeros(len(x), dtype=DT)),
            r"policy must map \(b, 2\) states to \(b, 1\)",
        ),
        (dict(model=OracleModel(ThreeStates())), r"model has \(n, m\) = \(3, 1\) but env has \(2, 1\)"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    env = MountainCarEnv()
    args = dict(model=OracleModel(env), env=env, policy=pump, x0=MC_STARTS, horizon=3) | kwargs
    with pytest.raises(ValueError, match=match):
        model_rollout(**args)


def test_horizon_zero_and_rollout_error_steps():
    env = MountainCarEnv()
    roll = model_rollout(OracleModel(env), env, pump, MC_STARTS, 0)
    assert roll.states.shape == (1, 5, 2) and roll.actions.shape == (0, 5, 1) and roll.alive.shape == (0, 5)
    with pytest.raises(ValueError, match="steps must be an int >= 1"):
        rollout_error(OracleModel(env), env, pump, MC_STARTS, steps=0)


def test_steps_that_are_not_alive_record_no_action_and_no_reward():
    env = MountainCarEnv()
    x0 = torch.tensor([[-0.5, 0.0], [0.3, 0.06], [0.44, 0.05]], dtype=DT)
    roll = model_rollout(CountingOracle(env, nan_above=0.35), env, pump, x0, 30)
    assert roll.n_failed == 2 and (~roll.alive).any()
    assert (roll.actions[~roll.alive] == 0).all() and (roll.rewards[~roll.alive] == 0).all()


def test_rollout_error_is_the_mean_gap_over_the_steps_alive_in_both():
    """Against the rollouts themselves: steps 1..T (not x_0), T = steps, only pairs alive in both; here the
    true car reaches the goal before the (too slow) model's does, so the alive masks differ."""
    env = MountainCarEnv()
    slow = torch.tensor([0.5, 1.0], dtype=DT)  # the model believes the car moves at half its velocity
    weak = type(
        "Weak",
        (),
        {"n": env.n, "m": env.m, "drift": staticmethod(lambda x: slow * env.drift(x)), "gain": env.gain},
    )()
    model = OracleModel(weak)
    x0 = torch.tensor([[0.4, 0.04], [-0.5, 0.0], [0.3, 0.06]], dtype=DT)
    steps = 7
    pred, true = model_rollout(model, env, pump, x0, steps), true_rollout(env, pump, x0, steps)
    assert (pred.alive & ~true.alive).any()  # the masks differ
    gaps = [
        float((pred.states[t + 1, i] - true.states[t + 1, i]).norm())
        for t in range(steps)
        for i in range(len(x0))
        if pred.alive[t, i] and true.alive[t, i]
    ]
    assert rollout_error(model, env, pump, x0, steps=steps) == pytest.approx(sum(gaps) / len(gaps), rel=1e-12)


def test_a_non_finite_a_makes_every_draw_non_finite():
    post = OracleModel(MountainCarEnv()).posterior(MC_STARTS)
    A = post.A.clone()
    A[0, 1] = math.nan
    F = sample_dynamics(Posterior(post.M, post.B, A), torch.Generator().manual_seed(0))
    assert torch.isnan(F).all()


class _NaNRewardCar(MountainCarEnv):
    """Mountain Car whose reward is NaN once the car is right of x_1 = 0.35."""

    def reward(self, x, u, x_next):
        return torch.where(x_next[:, 0] > 0.35, math.nan, super().reward(x, u, x_next))


def test_a_non_finite_reward_fails_the_rollout():
    env = _NaNRewardCar()
    x0 = torch.tensor([[-0.5, 0.0], [0.3, 0.06]], dtype=DT)
    roll = model_rollout(OracleModel(env), env, pump, x0, 10)
    assert roll.failed.tolist() == [False, True] and not roll.alive[0, 1]
    assert torch.isfinite(roll.rewards).all()


def test_an_indexed_policy_receives_the_batch_rows_of_the_running_rollouts():
    """Row 1 reaches the goal in its first step: later calls get the original rows 0 and 2."""
    env = MountainCarEnv()
    x0 = torch.tensor([[-0.5, 0.0], [0.44, 0.05], [-0.4, 0.0]], dtype=DT)
    calls = []

    def policy(x, rows):
        calls.append(rows.tolist())
        return pump(x)

    roll = model_rollout(OracleModel(env), env, policy, x0, 3, indexed=True)
    assert roll.terminated[0].tolist() == [False, True, False]
    assert calls == [[0, 1, 2], [0, 2], [0, 2]]
