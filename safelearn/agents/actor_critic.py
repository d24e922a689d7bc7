"""One-step actor-critic (thesis Algorithm 1) with the safety-constrained surrogate reward (3.13), batched.

For a batch of b transitions (x, u, r, x', terminal) and the chance constraint c = c⁽ʳ⁾(x, u) (3.7) of each
applied pair, one :meth:`ActorCritic.update` is

    r̃ = r − λ·penalty(c),   penalty(c) = c ("literal", (3.13)) or max(c, 0) ("hinge")           (3.13)
    δ = r̃ + γ(1 − terminal)·v(x') − v(x)                                                        (2.46)
    critic: one Adam step on mean ½δ²   (semi-gradient: v(x') is a constant target)             (2.47)
    actor:  one Adam step on mean −δ·log π(u|x)   (δ held constant)                              (2.49)

The batch mean makes b = 1 (one true-system step) exactly Algorithm 1 with Adam for the plain gradient step;
model rollouts pass many transitions at once. `terminal` means x' ends the episode (gymnasium's
`terminated`, not a time-limit truncation, after which v(x') still counts).

Reparameterised penalty (``reparameterize=True``): the immediate penalty's gradient is taken pathwise, through
the action, with the caller's differentiable ``constraint(u) -> c`` at the batch's states (e.g.
:func:`safelearn.chance.constraint_fn`):

    actor loss = mean −(δ + λ·penalty(c))·log π(u|x) + λ·mean penalty(constraint(μ(x) + σ(x)ε))

The score-function term −λ·penalty(c)·∇log π and the pathwise term λ·∇_u penalty·∂u/∂θ are two unbiased
estimates of the same gradient ∇_θ E_u[λ·penalty(c(x, u))]; the pathwise one replaces the other instead of
being added to it (which would count the immediate penalty twice: on the toy of tests/agents/test_learning.py
the optimum would move from 1 − λ/2 to 1 − λ). Future penalties still reach the actor through v(x') in δ, and
the critic learns the penalised return either way. ε = (u − μ(x))/σ(x) is recovered from the sampled u, so
μ + σε is the very action taken (sampled by :meth:`GaussianActor.sample` under the current parameters) and
carries the gradient.

Fail safe: a non-finite c (a failed verification: ``chance_constraint`` returns +inf) is treated as a
violation c = ``failed_c`` (a finite, large value in the units of c), so NaN or inf never reaches the
networks; the number of such pairs is returned as ``n_failed``. The default 100 is above every |c| of the two
thesis systems under the oracle model with p = 0.95, ζ = 0.1 (Mountain Car: c ∈ [−1.5, 0.7] over its state
box; pendulum: c ∈ [−73, 71] over θ, θ̇ ∈ [−8, 8]); choose it per system.

γ defaults to 0.99 (the thesis does not print it): the usual choice (the stable-baselines3 and CleanRL
defaults), with an effective horizon 1/(1 − γ) = 100 steps, on the order of the ~100 steps a pumping
policy needs to reach the Mountain Car goal, so the goal reward propagates back to the start (DESIGN §3.1
Fact 3 measured learning with it).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from numbers import Real
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor
from torch.optim.adam import adam

from safelearn.agents.features import DTYPE
from safelearn.agents.networks import GaussianActor, LinearCritic
from safelearn.errors import ArgumentError

PENALTIES = ("literal", "hinge")
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class UpdateInfo(NamedTuple):
    """What one :meth:`ActorCritic.update` computed (tensors detached, before the parameter steps).

    Attributes:
        td_error: (b,) δ of (2.46).
        reward: (b,) the surrogate reward r̃ = r − λ·penalty(c) of (3.13).
        penalty: (b,) the term λ·penalty(c) subtracted from r (with failed c replaced by failed_c).
        log_prob: (b,) log π(u|x).
        critic_loss: mean ½δ².
        actor_loss: mean −δ·log π(u|x) (+ λ·mean penalty of the reparameterised action).
        n_failed: number of pairs whose c was non-finite (treated as c = failed_c).
    """

    td_error: Tensor
    reward: Tensor
    penalty: Tensor
    log_prob: Tensor
    critic_loss: float
    actor_loss: float
    n_failed: int


class ActorCritic:
    """Algorithm 1 with the surrogate (3.13); see the module docstring.

    Args:
        actor: the Gaussian policy π_θ (Table 4.1).
        critic: the state-value function v_w (Table 4.2).
        actor_lr: Adam learning rate η_θ (thesis 4e-5).
        critic_lr: Adam learning rate η_w (thesis 1e-5).
        gamma: discount factor γ ∈ [0, 1].
        penalty: "literal" (penalty(c) = c, thesis (3.13)) or "hinge" (max(c, 0)).
        failed_c: the value a non-finite c is replaced by, finite and > 0 (a violation).
        reparameterize: also differentiate λ·penalty(c) through the action (needs `constraint` in update).
    """

    def __init__(
        self,
        actor: GaussianActor,
        critic: LinearCritic,
        actor_lr: float = 4e-5,
        critic_lr: float = 1e-5,
        gamma: float = 0.99,
        penalty: str = "literal",
        failed_c: float = 100.0,
        reparameterize: bool = False,
    ) -> None:
        if not isinstance(actor, GaussianActor) or not isinstance(critic, LinearCritic):
            raise ArgumentError(
                f"actor must be a GaussianActor and critic a LinearCritic; got {type(actor).__name__}, "
                f"{type(critic).__name__}"
            )
        for name, lr in (("actor_lr", actor_lr), ("critic_lr", critic_lr)):
            if not (isinstance(lr, Real) and math.isfinite(lr) and lr > 0):
                raise ArgumentError(f"{name} must be a finite number > 0; got {lr!r}")
        if not (isinstance(gamma, Real) and 0.0 <= gamma <= 1.0):
            raise ArgumentError(f"gamma must be a number in [0, 1]; got {gamma!r}")
        if penalty not in PENALTIES:
            raise ArgumentError(f"penalty must be one of {PENALTIES}; got {penalty!r}")
        if not (isinstance(failed_c, Real) and math.isfinite(failed_c) and failed_c > 0):
            raise ArgumentError(f"failed_c must be a finite number > 0; got {failed_c!r}")
        self.actor = actor
        self.critic = critic
        self.gamma = float(gamma)
        self.penalty = penalty
        self.failed_c = float(failed_c)
        self.reparameterize = bool(reparameterize)
        self.actor_optimizer = torch.optim.Adam(actor.parameters(), lr=actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(critic.parameters(), lr=critic_lr, fused=True)

    def update(
        self,
        x: Tensor,
        u: Tensor,
        reward: Tensor,
        x_next: Tensor,
        terminal: Tensor,
        c: Tensor,
        lam: float,
        constraint: Callable[[Tensor], Tensor] | None = None,
    ) -> UpdateInfo:
        """One actor and one critic step on a batch of b transitions (Algorithm 1, lines 6-8, with (3.13)).

        Args:
            x: (b, n) states.
            u: (b, m) the sampled (unclipped) actions.
            reward: (b,) rewards r(x, u, x').
            x_next: (b, n) next states.
            terminal: (b,) bool, x' ends the episode.
            c: (b,) chance constraint c⁽ʳ⁾(x, u) of (3.7); non-finite = failed (treated as failed_c).
            lam: Lagrange multiplier λ >= 0.
            constraint: u (b, m) -> c (b,) at the states x, differentiable; required with reparameterize,
                ignored without.

        Returns:
            UpdateInfo.
        """
        x, u, reward, x_next, terminal, c = self._check_batch(x, u, reward, x_next, terminal, c)
        lam = _check_lam(lam)
        if self.reparameterize and constraint is None:
            raise ArgumentError("constraint must be given (a callable u -> c) when reparameterize=True")
        phi = self.critic.features(x)  # (b, n_components)
        return self.update_on_features(
            phi, self.critic.features(x_next), x, u, reward, terminal, c, lam, constraint
        )

    def update_on_features(
        self,
        phi: Tensor,
        phi_next: Tensor,
        x: Tensor,
        u: Tensor,
        reward: Tensor,
        terminal: Tensor,
        c: Tensor,
        lam: float,
        constraint: Callable[[Tensor], Tensor] | None = None,
    ) -> UpdateInfo:
        """:meth:`update` on the critic's features φ(x), φ(x') (b, n_components), computed once for a whole
        rollout by the caller, with the batch taken as validated (the model-based inner loop).

        The closed-form steps run in numpy on views of the weights (a batch is a few hundred floats, where a
        numpy operation costs a fifth of a torch one); the parameter updates are torch's Adam (`_adam_step`)."""
        # Surrogate reward (3.13): r̃ = r − λ·penalty(c⁽ʳ⁾(x, u)); a failed c counts as a violation.
        c = c.detach()
        failed = ~np.isfinite(c.numpy())  # (b,)
        penalty = lam * self._penalty(c).numpy()  # (b,)
        surrogate = reward.detach().numpy() - penalty  # (b,)
        td_error, critic_loss = self._critic_step(phi.numpy(), phi_next.numpy(), terminal.numpy(), surrogate)
        phi_actor = phi if self.actor.features is self.critic.features else self.actor.features(x)
        if self.reparameterize:
            log_prob, actor_loss = self._pathwise_actor_step(
                x, u, phi_actor, torch.from_numpy(td_error), torch.from_numpy(penalty), lam, constraint
            )
        else:
            log_prob, actor_loss = self._actor_step(u.detach().numpy(), phi_actor.numpy(), td_error)
        return UpdateInfo(
            td_error=torch.from_numpy(td_error),
            reward=torch.from_numpy(surrogate),
            penalty=torch.from_numpy(penalty),
            log_prob=torch.as_tensor(log_prob),
            critic_loss=float(critic_loss),
            actor_loss=float(actor_loss),
            n_failed=int(failed.sum()),
        )

    @torch.no_grad()
    def _critic_step(
        self, phi: np.ndarray, phi_next: np.ndarray, terminal: np.ndarray, surrogate: np.ndarray
    ) -> tuple[np.ndarray, float]:
        """The TD error (2.46) of the surrogate reward and the critic step (2.47); returns (δ (b,), the loss).

        The gradient of ½·mean δ² in closed form (v is linear in φ): ∂/∂w = −mean δ·φ, ∂/∂b = −mean δ."""
        head = self.critic.value_head
        w, bias = head.weight.detach().numpy()[0], float(head.bias)
        v_next = phi_next @ w + bias  # (b,) no bootstrap from a terminal x'
        td_error = surrogate + self.gamma * ~terminal * v_next - (phi @ w + bias)  # (b,)
        critic_loss = 0.5 * float(np.square(td_error).mean())
        grad_v = -td_error / td_error.shape[0]  # (b,) ∂ loss / ∂ v(x)
        _adam_step(self.critic_optimizer, [(grad_v @ phi)[None], grad_v.sum(keepdims=True)])
        return td_error, critic_loss  # w ← w + η_w δ ∇_w v(x)

    @torch.no_grad()
    def _actor_step(self, u: np.ndarray, phi: np.ndarray, td_error: np.ndarray) -> tuple[np.ndarray, float]:
        """The actor step (2.49) with the critic's δ; returns (log π(u|x) (b,), the loss).

        The gradient of −mean δ·log π(u|x) in closed form through the heads of N(μ, σ²), σ = softplus(s) +
        min_std: ∂ log π/∂μ = (u − μ)/σ², ∂ log π/∂σ = (u − μ)²/σ³ − 1/σ, ∂σ/∂s = sigmoid(s)."""
        actor = self.actor
        heads = (actor.mean_head, actor.std_head)
        (Wm, bm), (Ws, bs) = ((h.weight.detach().numpy(), h.bias.detach().numpy()) for h in heads)
        mean = phi @ Wm.T + bm  # (b, m)
        pre = phi @ Ws.T + bs  # (b, m)
        above = pre > 20.0  # torch's softplus threshold: softplus(s) = s there
        std = np.where(above, pre, np.log1p(np.exp(np.minimum(pre, 20.0)))) + actor.min_std
        z = (u - mean) / std
        log_prob = (-0.5 * np.square(z) - np.log(std) - _LOG_SQRT_2PI).sum(-1)  # (b,)  independent over m
        actor_loss = -float((td_error * log_prob).mean())
        weight = (-td_error / td_error.shape[0])[:, None]  # (b, 1) ∂ loss / ∂ log π
        grad_mean = weight * z / std  # (b, m)
        grad_pre = weight * (np.square(z) - 1.0) / std * np.where(above, 1.0, 0.5 + 0.5 * np.tanh(0.5 * pre))
        _adam_step(
            self.actor_optimizer,
            [grad_mean.T @ phi, grad_mean.sum(0), grad_pre.T @ phi, grad_pre.sum(0)],
        )  # θ ← θ + η_θ δ ∇_θ log π(u|x)
        return log_prob, actor_loss

    def _pathwise_actor_step(
        self,
        x: Tensor,
        u: Tensor,
        phi: Tensor,
        td_error: Tensor,
        penalty: Tensor,
        lam: float,
        constraint: Callable[[Tensor], Tensor],
    ) -> tuple[Tensor, Tensor]:
        """The actor step (2.49) with the immediate penalty's gradient taken pathwise (autograd through
        ``constraint``), so δ carries r in place of r̃; returns (log π(u|x) (b,), the loss)."""
        policy = self.actor.distribution(x, phi)
        log_prob = policy.log_prob(u).sum(-1)  # (b,)  independent over m
        eps = ((u - policy.loc) / policy.scale).detach()  # (b, m)  the ε that produced u
        u_path = policy.loc + policy.scale * eps  # (b, m)  = u, differentiable in θ
        score = -((td_error + penalty).detach() * log_prob).mean()
        actor_loss = score + lam * self._penalty(constraint(u_path)).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()
        return log_prob.detach(), actor_loss.detach()

    def state_dict(self) -> dict[str, Any]:
        """Actor and critic weights and both optimiser states (the frozen features are saved apart)."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned."""
        missing = {"actor", "critic", "actor_optimizer", "critic_optimizer"} - set(state)
        if missing:
            raise ArgumentError(f"state is missing the keys {sorted(missing)}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])

    def _penalty(self, c: Tensor) -> Tensor:
        """penalty(c) (b,): c or max(c, 0), with non-finite c replaced by failed_c (no gradient there)."""
        c = torch.where(torch.isfinite(c), c, torch.full_like(c, self.failed_c))
        return c if self.penalty == "literal" else c.clamp(min=0.0)

    def _check_batch(self, *tensors: Tensor) -> tuple[Tensor, ...]:
        """Validate and convert (x, u, reward, x_next, terminal, c) of one batch."""
        names = ("x", "u", "reward", "x_next", "terminal", "c")
        x, u, reward, x_next, terminal, c = (torch.as_tensor(t) for t in tensors)
        n, m = self.actor.features.n, self.actor.m
        b = x.shape[0] if x.ndim == 2 else -1
        expected = ((b, n), (b, m), (b,), (b, n), (b,), (b,))
        for name, t, shape in zip(names, (x, u, reward, x_next, terminal, c), expected, strict=True):
            if b < 1 or tuple(t.shape) != shape:
                raise ArgumentError(
                    f"{name} must have shape {shape if b >= 1 else '(b >= 1, n)'} (b transitions, n={n}, "
                    f"m={m}); got {tuple(t.shape)}"
                )
        if terminal.dtype != torch.bool:
            if not bool(((terminal == 0) | (terminal == 1)).all()):
                raise ArgumentError(
                    f"terminal must be bool (or 0/1); got dtype {terminal.dtype} with other values"
                )
            terminal = terminal.to(torch.bool)
        x, u, reward, x_next = (t.to(DTYPE) for t in (x, u, reward, x_next))
        for name, t in (("x", x), ("u", u), ("reward", reward), ("x_next", x_next)):
            if not bool(torch.isfinite(t).all()):
                raise ArgumentError(
                    f"{name} must be finite; got {int((~torch.isfinite(t)).sum())} NaN/inf entries"
                )
        return x, u, reward, x_next, terminal, c.to(DTYPE)


def _adam_step(optimizer: torch.optim.Adam, grads: list[np.ndarray]) -> None:
    """One step of ``optimizer`` with the given gradients of its parameters (in their order): torch's fused
    Adam (`torch.optim.adam.adam`, what ``Adam(fused=True).step`` runs) on the optimizer's own state, so its
    state_dict stays that of a stepped torch Adam, without the per-call bookkeeping of ``Optimizer.step``
    (hooks, profiling, grouping), which costs four times the update itself at these sizes."""
    (group,) = optimizer.param_groups
    params = group["params"]
    states = [optimizer.state[p] for p in params]
    for p, state in zip(params, states, strict=True):
        if not state:  # as Adam.step initialises it (a fused step counter is a float32 scalar)
            state.update(
                step=torch.zeros((), dtype=torch.float32),
                exp_avg=torch.zeros_like(p, memory_format=torch.preserve_format),
                exp_avg_sq=torch.zeros_like(p, memory_format=torch.preserve_format),
            )
    beta1, beta2 = group["betas"]
    adam(
        params,
        [torch.from_numpy(np.ascontiguousarray(g)) for g in grads],
        [state["exp_avg"] for state in states],
        [state["exp_avg_sq"] for state in states],
        [],
        [state["step"] for state in states],
        fused=True,
        amsgrad=False,
        beta1=beta1,
        beta2=beta2,
        lr=group["lr"],
        weight_decay=group["weight_decay"],
        eps=group["eps"],
        maximize=group["maximize"],
    )


def _check_lam(lam: float) -> float:
    if isinstance(lam, bool) or not isinstance(lam, Real) or not (math.isfinite(lam) and lam >= 0):
        raise ArgumentError(f"lam must be a finite number >= 0; got {lam!r}")
    return float(lam)
