"""Evaluation from the system's start grid through the library's own evaluation, so success is defined once.

An SB3 policy becomes an actor with ``mean_action(x)`` (`SB3Actor`: its deterministic ``predict`` on the batch of
states, normalised first where the training environments normalise observations), and `GridEvaluator` runs it
with `safelearn.agents.episodes.evaluate_policy` on the safelearn system behind the training environment
(`safelearn.wrappers.system_of`: gymnasium's MountainCarContinuous-v0 is the semi-implicit Mountain Car) from
every start of ``start_grid(geometry.evaluation.grid)`` for the environment's episode limit, optionally behind a
shield (a policy trained behind `SafetyFilter`, deployed behind its filter). Success and safe success are
`Evaluation.success` / `safe_success` with the system's ``success_return`` and ``hold``: the goal reached, the
goal region held over the last ``hold`` steps, or the return, from every start; safely: no unsafe state in any
evaluated trajectory. Evaluation steps are measurements: never training data, never training steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from torch import Tensor

from safelearn.agents.episodes import Evaluation, evaluate_policy
from safelearn.envs.base import ControlAffineEnv


class SB3Actor:
    """An SB3 policy as the library's actor: ``mean_action(x)`` (b, n) -> (b, m), the deterministic action of
    ``model.predict`` on raw states (normalised first when ``venv`` is a VecNormalize)."""

    def __init__(self, model: BaseAlgorithm, venv: VecEnv | None = None) -> None:
        self.model, self.venv = model, venv

    def mean_action(self, x: Tensor) -> Tensor:
        obs = x.detach().numpy()
        if isinstance(self.venv, VecNormalize):
            obs = self.venv.normalize_obs(obs)
        action = np.asarray(self.model.predict(obs, deterministic=True)[0], dtype=np.float64)
        return torch.as_tensor(action).reshape(len(x), -1)


class Check(NamedTuple):
    """One grid evaluation (the library's `Evaluation`) judged with the system's success return (None: the goal
    or, with hold, the held goal decides)."""

    result: Evaluation
    target: float | None

    @property
    def succeeded(self) -> np.ndarray:
        """(k,) bool, success from each start."""
        return self.result.succeeded(self.target).numpy()

    @property
    def success(self) -> bool:
        return self.result.success(self.target)

    @property
    def safe_success(self) -> bool:
        return self.result.safe_success(self.target)

    def metrics(self, prefix: str = "eval") -> dict[str, float]:
        """The library's ``eval/*`` metrics and the number of starts that succeed."""
        out = self.result.metrics(prefix, target=self.target)
        return out | {f"{prefix}/successes": float(self.succeeded.sum())}


@dataclass
class GridEvaluator:
    """The policy's mean action from every start of a grid on the true system (`evaluate_policy`).

    Args:
        system: the safelearn system behind the training environment.
        starts: (k, n) start states.
        horizon: steps per trajectory at most (the environment's episode limit).
        target: the success return (None: the goal decides).
        hold: a goal to keep over the last ``hold`` steps (None: to reach).
    """

    system: ControlAffineEnv
    starts: Tensor
    horizon: int
    target: float | None = None
    hold: int | None = None

    def __call__(self, actor: Any, shield: Any = None) -> Check:
        """Evaluate ``actor`` (``mean_action``), behind ``shield`` (``filter_batch``) if given."""
        result = evaluate_policy(self.system, actor, self.starts, self.horizon, shield=shield, hold=self.hold)
        return Check(result, self.target)


class Checkpoint(NamedTuple):
    """One periodic evaluation during training: the training steps consumed before it and its result."""

    steps: int
    check: Check


def first_safe_success(checkpoints: Sequence[Checkpoint]) -> float:
    """Training steps at the first evaluation that shows a safe success (NaN if none does)."""
    return next((float(c.steps) for c in checkpoints if c.check.safe_success), math.nan)


def first_success(checkpoints: Sequence[Checkpoint]) -> float:
    """Training steps at the first evaluation that shows a success, safe or not (NaN if none does)."""
    return next((float(c.steps) for c in checkpoints if c.check.success), math.nan)
