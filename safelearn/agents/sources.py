"""Where a policy optimiser gets its experience (thesis Algorithm 3, line 2): the true system or the model.

Both sources roll a batch of policies out with the env's integrator, action box, reward and termination, and
hand out start states; they differ in what a step is:

- `TrueSystem`: the env itself (Experiment 2, model-free). Every step is true-system data and is counted
  (`steps`), and so is every unsafe state it reaches (`unsafe_visits`). With a ``shield`` (a CBF-QP filter,
  beyond the thesis) the applied action is the filter's repair of the policy's; repairs and fallbacks are
  counted. It also hands out the env-reset seeds of online episodes (`reset_seed`).
- `LearnedModel`: the dynamics belief (Experiment 3, model-based): x_{t+1} from the posterior mean of F or a
  matrix-normal draw per state and step (``mode``), starts from the initial-state distribution or branched
  from visited true states (``starts``). It costs no true-system data.

The chance constraint c⁽ʳ⁾ (3.7) of either is computed under ``belief``, the current GP (thesis 4.6: the
model-free learner uses the GP for c only).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import ClassVar

import numpy as np
import torch
from torch import Tensor

from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.exploration.qp_filter import QPFilter
from safelearn.models.base import DynamicsModel
from safelearn.models.rollout import MODES, Policy, Rollout, model_rollout, true_rollout

STARTS = ("initial", "branch")


class DataSource(ABC):
    """Experience for a policy optimiser (module docstring).

    Args:
        env: the system (integrator, action box, reward, termination, start distribution).
        belief: the dynamics belief that gives the chance constraint (and, for the model, the dynamics).
        horizon: steps per rollout or episode.
        rng: draws the start states.

    Attributes:
        steps: true-system steps consumed so far (always 0 for the model).
        unsafe_visits: unsafe states reached on the true system so far (always 0 for the model).
    """

    true_system: ClassVar[bool]

    def __init__(
        self, env: ControlAffineEnv, belief: DynamicsModel, horizon: int, rng: np.random.Generator
    ) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ArgumentError(f"horizon must be an int >= 1; got {horizon!r}")
        self.env, self.belief, self.horizon, self.rng = env, belief, horizon, rng
        self.steps = 0
        self.unsafe_visits = 0

    def starts(self, b: int) -> Tensor:
        """b start states (b, n), drawn from the env's initial-state distribution."""
        return torch.as_tensor(
            np.stack([self.env.sample_initial_state(self.rng) for _ in range(b)]), dtype=torch.float64
        )

    @abstractmethod
    def rollout(
        self, policy: Policy, x0: Tensor, *, indexed: bool = False, horizon: int | None = None
    ) -> Rollout:
        """Roll ``policy`` out from every start x0 (b, n) for `horizon` steps, or fewer (``horizon``); an
        ``indexed`` policy is called as policy(x, rows) (`safelearn.models.rollout`)."""

    def _horizon(self, horizon: int | None) -> int:
        return self.horizon if horizon is None else min(int(horizon), self.horizon)


class TrueSystem(DataSource):
    """The true system as a data source (module docstring); ``shield`` repairs the applied actions."""

    true_system = True

    def __init__(
        self,
        env: ControlAffineEnv,
        belief: DynamicsModel,
        horizon: int,
        rng: np.random.Generator,
        reset_seeds: Callable[[int], int],
        shield: QPFilter | None = None,
    ) -> None:
        super().__init__(env, belief, horizon, rng)
        self.shield = shield
        self._reset_seeds = reset_seeds
        self.episodes = 0
        self.shield_repairs = 0
        self.shield_fallbacks = 0

    def reset_seed(self) -> int:
        """The env-reset seed of the next online episode (episode 1, 2, ...)."""
        self.episodes += 1
        return self._reset_seeds(self.episodes)

    def record(self, steps: int, unsafe_visits: int) -> None:
        """Count an online episode's true-system steps and unsafe states."""
        self.steps += int(steps)
        self.unsafe_visits += int(unsafe_visits)

    def rollout(
        self, policy: Policy, x0: Tensor, *, indexed: bool = False, horizon: int | None = None
    ) -> Rollout:
        applied = self._shielded(policy, indexed) if self.shield is not None else policy
        roll = true_rollout(self.env, applied, x0, self._horizon(horizon), indexed=indexed)
        h = self.env.barriers.min_h(roll.states[1:].reshape(-1, self.env.n)).reshape(roll.alive.shape)
        self.record(int(roll.alive.sum()), int(((h < 0) & roll.alive).sum()))
        return roll

    def _shielded(self, policy: Policy, indexed: bool) -> Policy:
        def applied(x: Tensor, *rows: Tensor) -> Tensor:
            u = self.env.clip_action(torch.as_tensor(policy(x, *rows), dtype=torch.float64))
            out = torch.empty_like(u)
            for i in range(x.shape[0]):
                result = self.shield.filter(x[i], u[i])
                self.shield_repairs += result.status == "solved"
                self.shield_fallbacks += result.status in ("fallback", "failed")
                out[i] = result.u.to(u)
            return out

        return applied if indexed else (lambda x: applied(x))


class LearnedModel(DataSource):
    """The dynamics belief as a data source (module docstring).

    Args:
        env, belief, horizon, rng: as `DataSource`.
        mode: "mean" (F̂ = M_k) or "sample" (a matrix-normal draw per state and step, from ``generator``).
        starts: "initial" (the initial-state distribution, the thesis) or "branch" (visited true states,
            from ``visited``).
        generator: the source of the draws of F (required for "sample").
        visited: returns the visited true states (k, n) (required for "branch").
    """

    true_system = False

    def __init__(
        self,
        env: ControlAffineEnv,
        belief: DynamicsModel,
        horizon: int,
        rng: np.random.Generator,
        mode: str = "mean",
        starts: str = "initial",
        generator: torch.Generator | None = None,
        visited: Callable[[], Tensor] | None = None,
    ) -> None:
        super().__init__(env, belief, horizon, rng)
        if mode not in MODES:
            raise ArgumentError(f"mode={mode!r}: allowed: {', '.join(MODES)}")
        if starts not in STARTS:
            raise ArgumentError(f"starts={starts!r}: allowed: {', '.join(STARTS)}")
        if mode == "sample" and generator is None:
            raise ArgumentError("mode='sample' needs a torch.Generator for the draws of F")
        if starts == "branch" and visited is None:
            raise ArgumentError("starts='branch' needs visited(), the visited true states")
        self.mode, self.start_kind, self.generator, self.visited = mode, starts, generator, visited

    def starts(self, b: int) -> Tensor:
        if self.start_kind == "branch":
            states = self.visited()
            return states[torch.as_tensor(self.rng.integers(0, len(states), size=b))]
        return super().starts(b)

    def rollout(
        self, policy: Policy, x0: Tensor, *, indexed: bool = False, horizon: int | None = None
    ) -> Rollout:
        return model_rollout(
            self.belief,
            self.env,
            policy,
            x0,
            self._horizon(horizon),
            mode=self.mode,
            generator=self.generator,
            indexed=indexed,
        )
