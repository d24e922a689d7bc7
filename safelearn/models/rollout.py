"""Rollouts on a dynamics model and on the true system (thesis Algorithm 3, lines 2–5; DESIGN §3.1).

A model rollout integrates the model's belief with the env's own integrator and known state limits:

    u_t = clip(π(x_t)),   F̂_t = M_k(x_t) ("mean") or F̂_t ~ MN(M_k(x_t), A, B_k(x_t, x_t)) ("sample"),
    x_{t+1}, clipped_t = env.integrate(x_t, F̂_t ū_t),   r_t = env.reward(x_t, u_t, x_{t+1}),

and stops at env.terminal(x_{t+1}). A "sample" draw is fresh for every state and step (independent across
them, not one consistent function draw). Non-finite output (model, policy or reward) ends that rollout and
is counted as failed; a stopped rollout keeps its last finite state and its later steps are masked out
(`Rollout.alive`). All rollouts of a batch advance together: one model call per step for the states still
running (`model.mean` for "mean", `model.posterior` for "sample"). An ``indexed`` policy is called as
policy(x, rows) with the batch rows of the states still running, so that each rollout of a batch can follow its
own policy (a population of candidate policies). No gradients flow through a rollout (the policy learner
recomputes log-probabilities from the stored states and actions).
"""

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.models.base import DTYPE, DynamicsModel, Posterior, _ubar

Policy = Callable[..., Tensor]  # (b, n) states [, (b,) batch rows if indexed] -> (b, m) actions
MODES = ("mean", "sample")


class Rollout(NamedTuple):
    """A batch of b rollouts of T steps (model or true system).

    Attributes:
        states: (T+1, b, n) x_0..x_T; a stopped rollout repeats its last state.
        actions: (T, b, m) applied (clipped) actions, 0 where not alive.
        rewards: (T, b) env.reward(x_t, u_t, x_{t+1}), 0 where not alive.
        terminated: (T, b) step t reached a terminal state (that step is still alive).
        alive: (T, b) step t is a valid transition: the rollout had neither terminated nor failed before it
            and did not fail in it.
        clipped: (T, b) a state limit was active in step t (False where not alive).
        failed: (b,) the rollout was ended by non-finite output.
        n_failed: number of failed rollouts.
    """

    states: Tensor
    actions: Tensor
    rewards: Tensor
    terminated: Tensor
    alive: Tensor
    clipped: Tensor
    failed: Tensor
    n_failed: int


def sample_dynamics(post: Posterior, generator: torch.Generator) -> Tensor:
    """One draw F = M + L_A Z L_Bᵀ per state, so vec F ~ N(vec M, B ⊗ A) (thesis 2.36), Z iid N(0, 1).

    L_S = V·diag(√max(λ, 0)) from the eigendecomposition S = V diag(λ) Vᵀ, exact for any PSD S including
    B = 0 (the oracle: F = M). A row with a non-finite M or B (or a non-finite A) gives NaN.

    Args:
        post: M (b, n, 1+m), B (b, 1+m, 1+m), A (n, n).
        generator: the source of Z.

    Returns:
        (b, n, 1+m) draws of F.
    """
    if not isinstance(generator, torch.Generator):
        raise ArgumentError(f"generator must be a torch.Generator; got {generator!r}")
    M, B, A = post
    finite = torch.isfinite(M).flatten(1).all(1) & torch.isfinite(B).flatten(1).all(1)
    finite &= bool(torch.isfinite(A).all())
    L_A = _psd_factor(torch.where(torch.isfinite(A), A, 0.0))  # (n, n)
    L_B = _psd_factor(torch.where(finite[:, None, None], B, 0.0))  # (b, 1+m, 1+m)
    Z = torch.randn(M.shape, generator=generator, dtype=M.dtype)
    F = M + L_A @ Z @ L_B.mT
    return torch.where(finite[:, None, None], F, math.nan)


def _psd_factor(S: Tensor) -> Tensor:
    """L with LLᵀ = S for symmetric PSD S (…, d, d), negative eigenvalues (rounding) set to 0."""
    lam, V = torch.linalg.eigh(S)
    return V * lam.clamp_min(0.0).sqrt().unsqueeze(-2)


def model_rollout(
    model: DynamicsModel,
    env: ControlAffineEnv,
    policy: Policy,
    x0: Tensor,
    horizon: int,
    mode: str = "mean",
    generator: torch.Generator | None = None,
    indexed: bool = False,
) -> Rollout:
    """Roll the policy out on the model's posterior from every start in x0 (b, n), see the module docstring.

    Args:
        model: the dynamics belief (n, m as env).
        env: supplies the integrator, state limits, action box, reward and termination.
        policy: (b, n) -> (b, m); may be stochastic with its own generator.
        x0: (b, n) start states.
        horizon: number of steps T >= 0.
        mode: "mean" (F̂ = M_k) or "sample" (a fresh matrix normal draw per state and step).
        generator: required for mode="sample".
        indexed: call the policy as policy(x, rows), rows (a,) the batch rows of x.
    """
    if mode not in MODES:
        raise ArgumentError(f"mode must be one of {MODES}; got {mode!r}")
    if mode == "sample" and not isinstance(generator, torch.Generator):
        raise ArgumentError(f"mode='sample' needs a torch.Generator as generator; got {generator!r}")
    if (model.n, model.m) != (env.n, env.m):
        raise ArgumentError(f"model has (n, m) = {(model.n, model.m)} but env has {(env.n, env.m)}")

    def xdot(x: Tensor, u: Tensor) -> Tensor:
        F = model.mean(x) if mode == "mean" else sample_dynamics(model.posterior(x), generator)
        return (F @ _ubar(u, model.m).unsqueeze(-1)).squeeze(-1)  # F̂ū, (b, n)

    return _rollout(env, policy, x0, horizon, xdot, indexed)


def true_rollout(
    env: ControlAffineEnv, policy: Policy, x0: Tensor, horizon: int, indexed: bool = False
) -> Rollout:
    """The same rollout on the true system, ẋ = F(x)ū (env.transition, batched)."""
    return _rollout(env, policy, x0, horizon, env.xdot, indexed)


def rollout_error(
    model: DynamicsModel, env: ControlAffineEnv, policy: Policy, x0: Tensor, steps: int = 20
) -> float:
    """Mean state gap (1/|P|) Σ_{(t, i) ∈ P} ‖x̂_t^i − x_t^i‖₂ of mean model rollouts from the true trajectories.

    Both start at x0 (b, n) under the same deterministic policy for `steps` steps; P holds the pairs
    t = 1..steps whose step t−1 is alive in both (the terminal state counts, later ones do not). The norm is in
    the env's state units, unweighted. Fail safe: inf if any model rollout failed or nothing is comparable.
    """
    if not isinstance(steps, int) or steps < 1:
        raise ArgumentError(f"steps must be an int >= 1; got {steps!r}")
    pred = model_rollout(model, env, policy, x0, steps, mode="mean")
    true = true_rollout(env, policy, x0, steps)
    both = pred.alive & true.alive  # (T, b): states[t + 1] valid in both
    if pred.n_failed or not both.any():
        return math.inf
    gap = (pred.states[1:] - true.states[1:]).norm(dim=-1)  # (T, b)
    return float(gap[both].mean())


@torch.no_grad()
def _rollout(
    env: ControlAffineEnv,
    policy: Policy,
    x0: Tensor,
    horizon: int,
    xdot: Callable[[Tensor, Tensor], Tensor],
    indexed: bool = False,
) -> Rollout:
    """The batched loop shared by model and true rollouts; xdot(x, u) -> (b, n) gives the state derivative."""
    x = torch.as_tensor(x0, dtype=DTYPE)
    if x.ndim != 2 or x.shape[1] != env.n or not torch.isfinite(x).all():
        raise ArgumentError(f"x0 must be a finite (batch, {env.n}) tensor; got shape {tuple(x.shape)}")
    if not isinstance(horizon, int) or horizon < 0:
        raise ArgumentError(f"horizon must be an int >= 0; got {horizon!r}")
    b, m = x.shape[0], env.m
    states = x.new_empty(horizon + 1, b, env.n)
    states[0] = x
    actions = x.new_zeros(horizon, b, m)
    rewards = x.new_zeros(horizon, b)
    terminated, alive, clipped = (torch.zeros(horizon, b, dtype=torch.bool) for _ in range(3))
    running = torch.ones(b, dtype=torch.bool)
    failed = torch.zeros(b, dtype=torch.bool)
    for t in range(horizon):
        states[t + 1] = states[t]
        idx = running.nonzero().squeeze(1)  # (a,) rollouts still running
        if idx.numel() == 0:
            continue
        xa = states[t, idx]  # (a, n)
        u = torch.as_tensor(policy(xa, idx) if indexed else policy(xa), dtype=DTYPE)
        if tuple(u.shape) != (idx.numel(), m):
            raise ArgumentError(
                f"policy must map (b, {env.n}) states to (b, {m}) actions; got {tuple(u.shape)}"
            )
        u = env.clip_action(u)
        x_next, clip = env.integrate(xa, xdot(xa, u))  # (a, n), (a,)
        r = env.reward(xa, u, x_next)  # (a,)
        ok = torch.isfinite(x_next).all(1) & torch.isfinite(r)  # fail safe: non-finite ends the rollout
        done = env.terminal(x_next) & ok
        good = idx[ok]
        states[t + 1, good] = x_next[ok]
        actions[t, good], rewards[t, good], clipped[t, good] = u[ok], r[ok], clip[ok]
        alive[t, good] = True
        terminated[t, idx] = done
        failed[idx[~ok]] = True
        running[idx[~ok | done]] = False
    return Rollout(states, actions, rewards, terminated, alive, clipped, failed, int(failed.sum()))
