"""Evaluation from the system's start grid, as the project evaluates its own policies.

The policy's deterministic action is run on the true system from every start of ``env.start_grid(counts)``
(`ControlAffineEnv.start_grid`, counts from ``geometry.evaluation.grid`` of the system's YAML), each start on its
own copy of the training environment, all copies stepped in lockstep so that the policy acts on one batch per
step (a safelearn system's copies in one batched `transition`, exactly what its ``step`` does row by row). A
trajectory ends when its environment terminates or after the environment's episode limit.

Success (one definition for the project and the baselines): from **every** start, the goal is reached (a visited
state with ``goal(x)``, Mountain Car) or the return is at least ``success_return`` (pendulum); a **safe**
success has, in addition, no unsafe state (h < 0) in any evaluated trajectory. Evaluation steps are
measurements: they are never training data and never counted as training steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import gymnasium
import numpy as np
import torch

from experiments.baselines.wrappers import barrier_value
from safelearn.barriers import Barrier
from safelearn.envs.base import ControlAffineEnv

Policy = Callable[[np.ndarray], np.ndarray]  # (b, n) observations -> (b, m) actions
Goal = Callable[[torch.Tensor], torch.Tensor]  # (b, n) states -> (b,) bool


class GridResult(NamedTuple):
    """One grid evaluation, per start (k starts).

    Attributes:
        returns: (k,) the environment's own reward summed over the trajectory (no penalty).
        goal: (k,) bool, a goal state was visited.
        unsafe: (k,) int, states with h < 0 visited.
        min_h: (k,) the lowest barrier value along the trajectory (start included).
        steps: (k,) steps taken.
        succeeded: (k,) bool, success from that start (goal reached, or return >= success_return).
    """

    returns: np.ndarray
    goal: np.ndarray
    unsafe: np.ndarray
    min_h: np.ndarray
    steps: np.ndarray
    succeeded: np.ndarray

    @property
    def success(self) -> bool:
        """Success from every start."""
        return bool(self.succeeded.all())

    @property
    def safe_success(self) -> bool:
        """Success from every start, and no evaluated trajectory visits an unsafe state."""
        return self.success and int(self.unsafe.sum()) == 0

    def metrics(self) -> dict[str, float]:
        """The ``eval/*`` metrics of this evaluation."""
        return {
            "eval/return": float(self.returns.mean()),
            "eval/successes": float(self.succeeded.sum()),
            "eval/success": float(self.success),
            "eval/safe_success": float(self.safe_success),
            "eval/unsafe_states": float(self.unsafe.sum()),
            "eval/min_h": float(self.min_h.min()),
            "eval/goal_rate": float(self.goal.mean()),
        }


@dataclass
class GridEvaluator:
    """Runs a policy from every start of a grid on copies of the true system.

    Args:
        make_env: builds one environment like the training one (its ``unwrapped.state`` is the state x).
        starts: (k, n) start states.
        horizon: steps per trajectory at most (the environment's episode limit).
        barrier: the system's barrier h.
        goal: the system's goal test on states, or None (no goal).
        success_return: success from a start needs this return (None: the goal decides).
    """

    make_env: Callable[[], gymnasium.Env]
    starts: np.ndarray
    horizon: int
    barrier: Barrier
    goal: Goal | None = None
    success_return: float | None = None

    def __post_init__(self) -> None:
        if (self.goal is None) == (self.success_return is None):
            raise ValueError("give exactly one success criterion: goal or success_return")
        self.starts = np.asarray(self.starts, dtype=np.float64)
        self.envs = [self.make_env().unwrapped for _ in range(len(self.starts))]

    def __call__(self, policy: Policy) -> GridResult:
        k = len(self.starts)
        obs = np.stack([self._reset(env, x0) for env, x0 in zip(self.envs, self.starts, strict=True)])
        returns, steps, unsafe = np.zeros(k), np.zeros(k, dtype=int), np.zeros(k, dtype=int)
        goal = np.zeros(k, dtype=bool)
        min_h = barrier_value(self.barrier, self.starts)
        active = np.ones(k, dtype=bool)
        step = self._step_batch if isinstance(self.envs[0], ControlAffineEnv) else self._step_each
        for _ in range(self.horizon):
            index = np.flatnonzero(active)
            if index.size == 0:
                break
            states, rewards, terminated = step(index, np.asarray(policy(obs[index])))
            obs[index] = states
            returns[index] += rewards
            steps[index] += 1
            active[index] = ~terminated
            h = barrier_value(self.barrier, states)
            unsafe[index] += h < 0.0
            min_h[index] = np.minimum(min_h[index], h)
            if self.goal is not None:
                goal[index] |= self.goal(torch.as_tensor(states)).numpy()
        succeeded = goal if self.success_return is None else returns >= self.success_return
        return GridResult(returns, goal, unsafe, min_h, steps, succeeded)

    def _step_each(self, index: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Step the environments ``index`` one by one: (b, n) next states, (b,) rewards, (b,) terminated."""
        out = [self.envs[i].step(a)[:3] for i, a in zip(index, actions, strict=True)]
        states = np.stack([np.asarray(self.envs[i].state, dtype=np.float64) for i in index])
        return states, np.array([o[1] for o in out], dtype=float), np.array([o[2] for o in out], dtype=bool)

    def _step_batch(self, index: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """`_step_each` for a safelearn system in one batched call: what its ``step`` does row by row."""
        env = self.envs[0]
        x = torch.as_tensor(np.stack([self.envs[i].state for i in index]), dtype=torch.float64)
        tr = env.transition(x, torch.as_tensor(actions, dtype=torch.float64).reshape(len(index), env.m))
        rewards, terminated = env.reward(x, tr.action, tr.state), env.terminal(tr.state)
        states = tr.state.numpy()
        for j, i in enumerate(index):
            self.envs[i].state = states[j].copy()
        return states, rewards.numpy().astype(float), terminated.numpy()

    @staticmethod
    def _reset(env: gymnasium.Env, x0: np.ndarray) -> np.ndarray:
        """Put an (unwrapped) environment at state x0; the observation is the state."""
        env.reset(seed=0)
        env.state = np.array(x0, dtype=np.float64)
        return np.array(x0, dtype=env.observation_space.dtype)


class Evaluation(NamedTuple):
    """One periodic evaluation during training: the training steps consumed before it and its result."""

    steps: int
    result: GridResult


def first_safe_success(evaluations: Sequence[Evaluation]) -> float:
    """Training steps at the first evaluation that shows a safe success (NaN if none does)."""
    return next((float(e.steps) for e in evaluations if e.result.safe_success), math.nan)


def first_success(evaluations: Sequence[Evaluation]) -> float:
    """Training steps at the first evaluation that shows a success, safe or not (NaN if none does)."""
    return next((float(e.steps) for e in evaluations if e.result.success), math.nan)
