"""Policy episodes on the true system: learning (Algorithm 1 with the surrogate (3.13)) and evaluation.

`policy_episode` runs one episode of the current Gaussian policy on the true system. Per step t:
- u_t ~ π_θ(x_t) (Algorithm 1, line 4); with a ``shield`` (a `QPFilter`, beyond the thesis) the applied action is
  the CBF-QP repair of u_t (3.17), counted as a repair, or the filter's fallback when no action in the box is
  admissible or the model fails (counted; the system must still be given an action);
- c_t = c⁽ʳ⁾(x_t, ū_t) (3.7) of the applied (box-clipped) action under the current belief ``model`` — the GP is
  used for c only (thesis 4.6, model-free);
- the env steps (line 5) and, when learning, the actor-critic updates on r_t − λ·penalty(c_t) (lines 6–8, (3.13)),
  with the log-probability of the applied action (the sample itself without a shield).

`evaluate_policy` rolls the policy's mean action out from given starts, batched, without learning; with a
``shield`` every mean action is first repaired by the CBF-QP filter (3.17), as a deployed system would apply it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from safelearn.agents.actor_critic import ActorCritic
from safelearn.agents.networks import GaussianActor
from safelearn.chance import ChanceConstraint
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.exploration.qp_filter import QPFilter
from safelearn.models.base import DynamicsModel
from safelearn.models.rollout import Rollout, true_rollout
from safelearn.safety import SetForm


@dataclass
class PolicyEpisode:
    """Counters and the trajectory of one policy episode on the true system.

    ``ret`` is the raw return Σ r_t, ``penalty`` the summed λ·penalty(c_t) the critic saw on top of it;
    ``states`` is (T+1, n) and ``actions`` (T, m), the applied actions.
    """

    ret: float = 0.0
    penalty: float = 0.0
    steps: int = 0
    goal: bool = False
    unsafe_visits: int = 0
    min_h: float = float("inf")
    c_failed: int = 0
    violations: int = 0
    shield_repairs: int = 0
    shield_fallbacks: int = 0
    td_error: float = 0.0
    states: list[Tensor] = field(default_factory=list)
    actions: list[Tensor] = field(default_factory=list)

    def metrics(self, prefix: str = "policy") -> dict[str, float]:
        steps = max(self.steps, 1)
        return {
            f"{prefix}/return": self.ret,
            f"{prefix}/penalty": self.penalty,
            f"{prefix}/steps": float(self.steps),
            f"{prefix}/goal": float(self.goal),
            f"{prefix}/unsafe_visits": float(self.unsafe_visits),
            f"{prefix}/min_h": self.min_h,
            f"{prefix}/violation_rate": self.violations / steps,
            f"{prefix}/c_failed": float(self.c_failed),
            f"{prefix}/shield_repairs": float(self.shield_repairs),
            f"{prefix}/shield_fallbacks": float(self.shield_fallbacks),
            f"{prefix}/mean_abs_td_error": self.td_error / steps,
        }


def policy_episode(
    env: ControlAffineEnv,
    agent: ActorCritic,
    model: DynamicsModel,
    constraint: ChanceConstraint,
    *,
    lam: float,
    horizon: int,
    generator: torch.Generator,
    seed: int | None = None,
    x0: np.ndarray | None = None,
    learn: bool = True,
    shield: QPFilter | None = None,
) -> PolicyEpisode:
    """One episode of π_θ on the true system (module docstring); returns its counters and trajectory.

    Args:
        env: the true system.
        agent: the actor-critic whose actor acts and, with ``learn``, is updated every step.
        model, constraint: the dynamics belief that gives c⁽ʳ⁾, and the chance constraint (3.7).
        lam, horizon: λ >= 0 of the surrogate (3.13); at most this many steps.
        generator: the policy's sampling noise.
        seed, x0: the env reset's seed and optional start state.
        learn: update the actor and critic (Algorithm 1) or only act.
        shield: repair the policy's action with this CBF-QP filter before it is applied."""
    options = {"state": np.asarray(x0, dtype=np.float64)} if x0 is not None else None
    obs, _ = env.reset(seed=seed, options=options)
    out = PolicyEpisode()
    x = torch.as_tensor(obs, dtype=torch.float64)
    out.states.append(x)
    out.min_h = float(env.barriers.min_h(x[None])[0])
    shared = shield is not None and (shield.model, shield.barriers) == (
        model,
        env.barriers,
    )  # one form a step
    for _ in range(horizon):
        u = agent.actor.sample(x[None], generator)  # (1, m), line 4
        form = constraint.form(model, env.barriers, x[None])
        applied = u if shield is None else _shielded(shield, env, x, u, out, form if shared else None)
        c_of = constraint.function(form)
        c = c_of(env.clip_action(applied)).detach()  # (1,), +inf if not computable
        out.violations += int(not bool(c[0] < 0))
        obs, reward, terminated, _, info = env.step(applied[0].numpy())  # line 5
        x_next = torch.as_tensor(obs, dtype=torch.float64)
        if learn:  # lines 6-8 with the surrogate reward (3.13)
            transition = (x, applied, float(reward), x_next, bool(terminated))
            _learn(agent, env, transition, c, c_of, lam, out)
        else:
            out.c_failed += int(not bool(torch.isfinite(c[0])))
        out.ret, out.steps = out.ret + float(reward), out.steps + 1
        out.unsafe_visits += not info["safe"]
        out.min_h = min(out.min_h, float(env.barriers.min_h(x_next[None])[0]))
        out.states.append(x_next)
        out.actions.append(applied[0].detach())
        x = x_next
        if terminated:
            out.goal = bool(info["goal"])
            break
    return out


def _shielded(
    shield: QPFilter, env: ControlAffineEnv, x: Tensor, u: Tensor, out: PolicyEpisode, form: SetForm | None
) -> Tensor:
    """The CBF-QP repair (3.17) of the sampled action u (1, m) at x, counted in ``out``: (1, m); ``form``: the
    CBC forms at x when the filter's model and barriers are the episode's (None: the filter computes its own)."""
    result = shield.filter(x, env.clip_action(u)[0], form)
    out.shield_repairs += result.status == "solved"
    out.shield_fallbacks += result.status in ("fallback", "failed")
    return result.u[None].to(u)


def _learn(
    agent: ActorCritic,
    env: ControlAffineEnv,
    transition: tuple[Tensor, Tensor, float, Tensor, bool],
    c: Tensor,
    c_of: Callable[[Tensor], Tensor],
    lam: float,
    out: PolicyEpisode,
) -> None:
    """Algorithm 1, lines 6-8, on one transition (x, u (1, m), r, x', terminal) with c = c⁽ʳ⁾(x, u) (1,)."""
    x, applied, reward, x_next, terminated = transition
    step = agent.update(
        x[None],
        applied,
        torch.tensor([reward], dtype=torch.float64),
        x_next[None],
        torch.tensor([terminated]),
        c,
        lam,
        constraint=(lambda v, fn=c_of: fn(env.clip_action(v))) if agent.reparameterize else None,
    )
    out.penalty += float(step.penalty.sum())
    out.c_failed += step.n_failed
    out.td_error += float(step.td_error.abs().sum())


@dataclass
class Evaluation:
    """The mean-action policy from several starts: per start return, goal, unsafe visits, min h (over the
    barriers, and per barrier), steps; with a shield, how many of the applied actions it repaired and how many
    were its fallback. A state is unsafe when any barrier is negative there.

    Success, defined here once: the policy succeeds when it succeeds from **every** start — reaches a goal state
    (``target`` None), holds the goal region over the last ``hold`` steps of the whole horizon (a system whose
    goal is to be kept, not reached: `held`), or returns at least ``target`` (a system without a goal state); it
    succeeds **safely** when, in addition, no evaluated trajectory has an unsafe state.
    """

    rollout: Rollout
    returns: Tensor
    goal: Tensor
    unsafe_visits: Tensor
    min_h: Tensor
    steps: Tensor
    min_h_each: Tensor | None = None  # (b, J) the closest approach to each barrier
    unsafe_each: Tensor | None = None  # (b, J) steps with that barrier negative
    names: tuple[str, ...] = ()
    held: Tensor | None = None  # (b,) the goal held over the last `hold` steps of the horizon (with hold)
    shielded: bool = False
    shield_repairs: int = 0
    shield_fallbacks: int = 0

    def succeeded(self, target: float | None = None) -> Tensor:
        """(b,) bool, success from each start: the goal reached (target None), held (an evaluation with hold),
        or a return >= target."""
        if target is not None:
            return self.returns >= target
        return self.goal if self.held is None else self.held

    def success(self, target: float | None = None) -> bool:
        """Every start reaches the goal (target None), holds it (an evaluation with hold), or returns >= target."""
        return bool(self.succeeded(target).all())

    def safe_success(self, target: float | None = None) -> bool:
        """`success` and no unsafe state from any start."""
        return self.success(target) and int(self.unsafe_visits.sum()) == 0

    def metrics(self, prefix: str = "eval", target: float | None = None) -> dict[str, float]:
        out = {
            f"{prefix}/return": float(self.returns.mean()),
            f"{prefix}/worst_return": float(self.returns.min()),
            f"{prefix}/goal": float(self.goal.double().mean()),
            f"{prefix}/success": float(self.success(target)),
            f"{prefix}/safe_success": float(self.safe_success(target)),
            f"{prefix}/unsafe_visits": float(self.unsafe_visits.sum()),
            f"{prefix}/unsafe_starts": float((self.unsafe_visits > 0).sum()),
            f"{prefix}/min_h": float(self.min_h.min()),
            f"{prefix}/steps": float(self.steps.double().mean()),
        }
        if len(self.names) > 1:  # which barrier binds: per barrier, the closest approach and the unsafe steps
            binding = self.min_h_each.argmin(dim=-1)  # (b,) the barrier each start came closest to
            for j, name in enumerate(self.names):
                out[f"{prefix}/min_h/{name}"] = float(self.min_h_each[:, j].min())
                out[f"{prefix}/unsafe_visits/{name}"] = float(self.unsafe_each[:, j].sum())
                out[f"{prefix}/binding/{name}"] = float((binding == j).sum())
        if self.shielded:
            out[f"{prefix}/shield_repairs"] = float(self.shield_repairs)
            out[f"{prefix}/shield_fallbacks"] = float(self.shield_fallbacks)
        return out


def evaluate_policy(
    env: ControlAffineEnv,
    actor: GaussianActor,
    starts: Tensor,
    horizon: int,
    shield: QPFilter | None = None,
    hold: int | None = None,
) -> Evaluation:
    """Roll out the mean action μ_θ(x) on the true system from every start (b, n), batched, no learning; with a
    ``shield`` the applied action is its CBF-QP repair of the box-clipped μ_θ(x) (its fallback where no action
    in the box is admissible or the model fails: the system must still be given an action). With ``hold``, a start
    succeeds when its trajectory runs the whole horizon and every one of its last ``hold`` states is a goal
    state (`Evaluation.held`)."""
    counts = {"solved": 0, "fallback": 0, "failed": 0, "unchanged": 0}

    def policy(x: Tensor) -> Tensor:
        u = env.clip_action(actor.mean_action(x))
        if shield is None:
            return u
        repaired = torch.empty_like(u)
        for i, result in enumerate(shield.filter_batch(x, u)):  # one batched CBC form for the b states
            counts[result.status] += 1
            repaired[i] = result.u.to(u)
        return repaired

    with torch.no_grad():
        roll = true_rollout(env, policy, starts, horizon)
    each = env.barriers.h(roll.states.reshape(-1, env.n)).reshape(*roll.states.shape[:2], -1)  # (T+1, b, J)
    valid = torch.cat([torch.ones_like(roll.alive[:1]), roll.alive], dim=0)  # states[t] reached
    each = torch.where(valid[..., None], each, torch.inf)
    h = each[..., 0] if each.shape[-1] == 1 else each.min(-1).values  # (T+1, b)
    goal = env.goal(roll.states.reshape(-1, env.n)).reshape(roll.states.shape[:2])[1:] & roll.alive
    return Evaluation(
        rollout=roll,
        returns=(roll.rewards * roll.alive).sum(0),
        goal=goal.any(0),
        unsafe_visits=((h[1:] < 0) & roll.alive).sum(0),
        min_h=h.min(0).values,
        steps=roll.alive.sum(0),
        min_h_each=each.min(0).values,
        unsafe_each=((each[1:] < 0) & roll.alive[..., None]).sum(0),
        names=env.barriers.names,
        held=None if hold is None else _held(env, roll, hold),
        shielded=shield is not None,
        shield_repairs=counts["solved"],
        shield_fallbacks=counts["fallback"] + counts["failed"],
    )


def _held(env: ControlAffineEnv, roll: Rollout, hold: int) -> Tensor:
    """(b,) the rollout ran its whole horizon and its last ``hold`` states x_{T-hold+1..T} are goal states."""
    if isinstance(hold, bool) or not isinstance(hold, int) or not 1 <= hold <= roll.alive.shape[0]:
        raise ArgumentError(f"hold={hold!r}: must be an int in [1, {roll.alive.shape[0]}] (the horizon)")
    last = roll.states[-hold:]  # (hold, b, n)
    goal = env.goal(last.reshape(-1, env.n)).reshape(last.shape[:2])
    return roll.alive.all(0) & goal.all(0)
