"""SafeLearningCBF, the safe-exploration phase: Algorithm 3 (verify, apply only admitted actions) and
Algorithm 4 (filter, apply the repaired action).

Per step t of an episode (thesis Algorithms 3–4, lines 7–18):
- the explorer proposes u_t ~ π_exp(x_t) (line 8);
- Algorithm 3 (explorer.filters is False): the pair is verified with c⁽ʳ⁾(x_t, u_t) < 0 (3.7) (lines 9–11);
  only an admitted action is applied to the true system (line 12), otherwise nothing is applied and the state
  stays x_t (the thesis's simulation semantics; on hardware this needs a backup policy, thesis 3.4.3);
- Algorithm 4 (explorer.filters is True): the explorer already repaired u_t with the CBF-QP (3.17) (line 13).
  The loop still verifies the repaired action under its own (p, ζ) and applies it when admitted (line 16), so
  its guarantee never rests on the filter's internals. When the QP fell back (no admissible action in the box),
  ``on_infeasible`` decides: ``"skip"`` (default, fail safe) or ``"apply"`` (the thesis's literal line 16). A
  failed filter (non-finite model or inputs) is never applied. All of these are counted.

A state at which nothing is admitted would hold the episode forever (every action is rejected, the state stays).
With ``patience`` set, after that many consecutive unapplied proposals the episode restarts from
``restart()`` (a fresh start state, counted as ``restarts``), or ends if no ``restart`` is given.

Only applied transitions are gathered, as (x, u, ẋ) with ẋ the forward finite difference (x_{t+1} − x_t)/dt
(thesis 3.5); transitions in which the environment clipped the state are not control-affine and are dropped
(counted as ``clipped``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from safelearn.envs.base import ControlAffineEnv
from safelearn.exploration.base import Explorer
from safelearn.models.base import DynamicsModel
from safelearn.safety import verify

ON_INFEASIBLE = ("skip", "apply")


class Transitions(NamedTuple):
    """Gathered GP data: states X (k, n), actions U (k, m), derivative targets Xdot (k, n)."""

    X: Tensor
    U: Tensor
    Xdot: Tensor

    @classmethod
    def empty(cls, n: int, m: int) -> Transitions:
        z = torch.zeros
        return cls(z(0, n, dtype=torch.float64), z(0, m, dtype=torch.float64), z(0, n, dtype=torch.float64))

    def __add__(self, other: Transitions) -> Transitions:  # type: ignore[override]
        return Transitions(*(torch.cat([a, b]) for a, b in zip(self, other, strict=True)))

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.X.shape[0])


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


def explore_episode(
    env: ControlAffineEnv,
    model: DynamicsModel,
    explorer: Explorer,
    *,
    p: float,
    zeta: float,
    bound: str = "cantelli",
    horizon: int,
    seed: int,
    x0: np.ndarray | None = None,
    on_infeasible: str = "skip",
    patience: int | None = None,
    restart: Callable[[], np.ndarray] | None = None,
) -> tuple[Transitions, EpisodeStats]:
    """Run one episode of safe exploration on the true system (Algorithm 3 or 4, lines 6–18).

    Args:
        env: the true system.
        model: the dynamics belief used for verification.
        explorer: proposes actions; ``explorer.filters`` selects Algorithm 4.
        p, zeta, bound: the chance constraint (3.4)–(3.7).
        horizon: T, the number of proposals (attempts) in the episode.
        seed: seeds the environment's reset.
        x0: start state (default: the environment's initial-state distribution).
        on_infeasible: Algorithm 4 only: ``"skip"`` or ``"apply"`` an action the QP could not make admissible.
        patience: consecutive unapplied proposals before a restart (None: never, the thesis's semantics).
        restart: draws the state to restart from; without it, running out of patience ends the episode.

    Returns:
        The applied, non-clipped transitions, and the episode's counters.
    """
    if on_infeasible not in ON_INFEASIBLE:
        raise ValueError(f"on_infeasible={on_infeasible!r}: allowed: {', '.join(ON_INFEASIBLE)}")
    if horizon < 1:
        raise ValueError(f"horizon={horizon}: must be >= 1")
    if patience is not None and patience < 1:
        raise ValueError(f"patience={patience}: must be None or >= 1")
    options = {"state": np.asarray(x0, dtype=np.float64)} if x0 is not None else None
    obs, _ = env.reset(seed=seed, options=options)
    explorer.reset()
    stats = EpisodeStats()
    X, U, Xdot = [], [], []
    streak = 0  # consecutive proposals not applied
    for _ in range(horizon):
        if patience is not None and streak >= patience:
            if restart is None:
                break
            obs, _ = env.reset(options={"state": np.asarray(restart(), dtype=np.float64)})
            explorer.reset()
            stats.restarts += 1
            streak = 0
        stats.attempts += 1
        streak += 1
        x = torch.as_tensor(obs, dtype=torch.float64)
        u = explorer.propose(x)  # line 8 (and 13 for a filter)
        check = verify(model, env.barrier, x[None], u[None], p=p, zeta=zeta, bound=bound)  # lines 9-11
        failed = check.n_failed > 0
        admitted = bool(check.admit[0])
        if explorer.filters:
            status = explorer.last.status
            stats.filtered += status == "solved"
            stats.infeasible += status == "fallback"
            failed = (
                failed or status == "failed"
            )  # one failure per step, whether the filter, the check or both
            admitted = admitted or (status == "fallback" and on_infeasible == "apply" and not check.n_failed)
        stats.failed += failed
        if not admitted:
            stats.rejected += 1
            continue
        action = u.detach().numpy().astype(env.action_space.dtype)
        obs, reward, terminated, _, info = env.step(action)  # line 12 / 16: sample the true dynamics
        stats.applied += 1
        streak = 0
        stats.ret += float(reward)
        stats.unsafe_visits += not info["safe"]
        if info["clipped"]:
            stats.clipped += 1
        else:  # line 13 / 17: store the transition
            X.append(x)
            U.append(torch.as_tensor(info["action"], dtype=torch.float64))  # the applied (clipped) action
            Xdot.append(torch.as_tensor(info["xdot"], dtype=torch.float64))
        if terminated:
            stats.goal = info["goal"]
            break
    if not X:
        return Transitions.empty(env.n, env.m), stats
    return Transitions(torch.stack(X), torch.stack(U), torch.stack(Xdot)), stats
