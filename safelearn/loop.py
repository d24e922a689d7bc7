"""SafeLearningCBF, the safe-exploration phase: Algorithm 3 (verify, apply only admitted actions) and
Algorithm 4 (filter, apply the repaired action).

Per step t of an episode (thesis Algorithms 3–4, lines 7–18):
- the explorer proposes u_t ~ π_exp(x_t) (line 8), a `Proposal` with its status;
- Algorithm 3 (status "proposed"): the pair is verified with c⁽ʳ⁾(x_t, u_t) < 0 (3.7) (lines 9–11); only an
  admitted action is applied to the true system (line 12), otherwise nothing is applied and the state stays x_t
  (the thesis's simulation semantics; on hardware this needs a backup policy, thesis 3.4.3);
- Algorithm 4 (a filter's status): the explorer already repaired u_t with the CBF-QP (3.17) (line 13). The loop
  still verifies the repaired action under the run's chance constraint and applies it when admitted (line 16),
  so its guarantee never rests on the filter's internals. When the QP fell back (no admissible action in the
  box), ``on_infeasible`` decides: ``"skip"`` (default, fail safe) or ``"apply"`` (the thesis's literal line 16).
  A failed filter (non-finite model or inputs) is never applied. All of these are counted.

A state at which nothing is admitted would hold the episode forever (every action is rejected, the state stays).
With ``patience`` set, after that many consecutive unapplied proposals the episode restarts from
``restart()`` (a fresh start state, counted as ``restarts``), or ends if no ``restart`` is given.

Only applied transitions are gathered, as (x, u, ẋ) with ẋ the forward finite difference (x_{t+1} − x_t)/dt
(thesis 3.5); transitions in which the environment clipped the state are not control-affine and are dropped
(counted as ``clipped``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from safelearn.chance import ChanceConstraint, joint
from safelearn.data import Transitions
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.exploration.base import Explorer, Proposal
from safelearn.models.base import DynamicsModel
from safelearn.safety import SetForm

ON_INFEASIBLE = ("skip", "apply")


@dataclass
class EpisodeStats:
    """Counters of one exploration episode."""

    attempts: int = 0
    applied: int = 0
    rejected: int = 0
    filtered: int = 0
    infeasible: int = 0
    failed: int = 0
    unsafe_visits: int = 0
    clipped: int = 0
    restarts: int = 0
    goal: bool = False
    ret: float = 0.0

    def metrics(self) -> dict[str, float]:
        """Namespaced per-episode metrics (``explore/...``)."""
        attempts = max(self.attempts, 1)
        return {
            "explore/attempts": self.attempts,
            "explore/applied": self.applied,
            "explore/rejected": self.rejected,
            "explore/rejection_rate": self.rejected / attempts,
            "explore/filtered": self.filtered,
            "explore/infeasible": self.infeasible,
            "explore/verify_failures": self.failed,
            "explore/unsafe_visits": self.unsafe_visits,
            "explore/clipped": self.clipped,
            "explore/restarts": self.restarts,
            "explore/goal": float(self.goal),
            "explore/return": self.ret,
        }


@dataclass
class Exploration:
    """One exploration episode's settings (module docstring).

    Attributes:
        horizon: T, the number of proposals (attempts) in the episode.
        on_infeasible: Algorithm 4 only: ``"skip"`` or ``"apply"`` an action the QP could not make admissible.
        patience: consecutive unapplied proposals before a restart (None: never, the thesis's semantics).
        restart: draws the state to restart from; without it, running out of patience ends the episode.
    """

    horizon: int
    on_infeasible: str = "skip"
    patience: int | None = None
    restart: Callable[[], np.ndarray] | None = None

    def __post_init__(self) -> None:
        if self.on_infeasible not in ON_INFEASIBLE:
            raise ArgumentError(f"on_infeasible={self.on_infeasible!r}: allowed: {', '.join(ON_INFEASIBLE)}")
        if self.horizon < 1:
            raise ArgumentError(f"horizon={self.horizon}: must be >= 1")
        if self.patience is not None and self.patience < 1:
            raise ArgumentError(f"patience={self.patience}: must be None or >= 1")


@dataclass
class _Gathered:
    X: list[Tensor] = field(default_factory=list)
    U: list[Tensor] = field(default_factory=list)
    Xdot: list[Tensor] = field(default_factory=list)

    def transitions(self, n: int, m: int) -> Transitions:
        if not self.X:
            return Transitions.empty(n, m)
        return Transitions(torch.stack(self.X), torch.stack(self.U), torch.stack(self.Xdot))


def admitted(
    proposal: Proposal,
    form: SetForm,
    constraint: ChanceConstraint,
    settings: Exploration,
    stats: EpisodeStats,
) -> bool:
    """Lines 9–11 (and 13–16): whether the proposal is applied, by the joint (3.7) over the system's barriers on
    the cone forms of its state (as `ChanceConstraint.verify`: +inf where not computable, a failure); counts
    rejections, repairs and failures."""
    c = float(joint(constraint.evaluate(form, proposal.u[None])[2])[0])
    check_failed, admit = math.isinf(c), c < 0
    failed = check_failed
    if proposal.filtered:
        stats.filtered += proposal.status == "solved"
        stats.infeasible += proposal.status == "fallback"
        failed = failed or proposal.status == "failed"  # one failure per step, the filter's or the check's
        apply = settings.on_infeasible == "apply" and not check_failed
        admit = admit or (proposal.status == "fallback" and apply)
    stats.failed += failed
    stats.rejected += not admit
    return admit


def explore_episode(
    env: ControlAffineEnv,
    model: DynamicsModel,
    explorer: Explorer,
    constraint: ChanceConstraint,
    settings: Exploration,
    *,
    seed: int,
    x0: np.ndarray | None = None,
) -> tuple[Transitions, EpisodeStats]:
    """Run one episode of safe exploration on the true system (Algorithm 3 or 4, lines 6–18).

    Args:
        env: the true system.
        model: the dynamics belief used for verification.
        explorer: proposes actions (a filter's status selects Algorithm 4).
        constraint: the chance constraint (3.4)–(3.7).
        settings: the episode's horizon, infeasible rule, patience and restarts.
        seed: seeds the environment's reset.
        x0: start state (default: the environment's initial-state distribution).

    Returns:
        The applied, non-clipped transitions, and the episode's counters.
    """
    options = {"state": np.asarray(x0, dtype=np.float64)} if x0 is not None else None
    obs, _ = env.reset(seed=seed, options=options)
    explorer.reset()
    stats, gathered, streak = EpisodeStats(), _Gathered(), 0  # streak: consecutive proposals not applied
    # the cone form of the last state verified: a rejection keeps x_t, so the next proposal reuses it
    at: tuple[Tensor, SetForm] | None = None
    for _ in range(settings.horizon):
        if settings.patience is not None and streak >= settings.patience:
            if settings.restart is None:
                break
            obs, _ = env.reset(options={"state": np.asarray(settings.restart(), dtype=np.float64)})
            explorer.reset()
            stats.restarts, streak = stats.restarts + 1, 0
        stats.attempts += 1
        x = torch.as_tensor(obs, dtype=torch.float64)
        proposal = explorer.propose(x)  # line 8 (and 13 for a filter)
        at = at if at and torch.equal(at[0], x) else (x, constraint.form(model, env.barriers, x[None]))
        if not admitted(proposal, at[1], constraint, settings, stats):
            streak += 1
            continue
        obs, reward, terminated, _, info = env.step(
            proposal.u.detach().numpy().astype(env.action_space.dtype)
        )
        stats.applied, stats.ret, streak = stats.applied + 1, stats.ret + float(reward), 0  # line 12 / 16
        stats.unsafe_visits += not info["safe"]
        if info["clipped"]:
            stats.clipped += 1
        else:  # line 13 / 17: store the transition (the applied, clipped action)
            gathered.X.append(x)
            gathered.U.append(torch.as_tensor(info["action"], dtype=torch.float64))
            gathered.Xdot.append(torch.as_tensor(info["xdot"], dtype=torch.float64))
        if terminated:
            stats.goal = info["goal"]
            break
    return gathered.transitions(env.n, env.m), stats
