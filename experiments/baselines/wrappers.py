"""The unsafe set as a cost on a training environment, and the counters of what it did.

`SafetyCost` wraps one gymnasium environment whose ``unwrapped.state`` is the system state x (gymnasium's
MountainCarContinuous and every safelearn system). After each step it evaluates the system's barrier at the next
state; a step into h(x') < 0 is an unsafe visit, counted in a `SafetyCounts` shared by the wrappers of one
training run (SB3's DummyVecEnv steps them in one process), and its reward becomes r − weight (variant
"penalty"; weight 0 is the unconstrained variant, which counts the same way). Behind a safety filter, a step whose
applied action differs from the agent's (``info["applied_action"]``, ``info["proposed_action"]``) can cost
``intervention`` times the change, the largest over the inputs as a fraction of the box's width (the agent
learns to propose what the filter lets through; 0, the default, leaves the reward alone).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
import torch

from safelearn.barriers import BarrierSet


@dataclass
class SafetyCounts:
    """Training steps, steps into the unsafe set, and the total penalty subtracted from the rewards."""

    steps: int = 0
    unsafe: int = 0
    penalty: float = 0.0


def barrier_value(barriers: BarrierSet, states: np.ndarray) -> np.ndarray:
    """min_j h_j(x) of states (b, n), or of one state (n,) as a batch of one: (b,) float64 (unsafe where < 0)."""
    x = np.asarray(states, dtype=np.float64)
    return barriers.min_h(torch.as_tensor(x.reshape(-1, x.shape[-1]))).numpy()


class SafetyCost(gymnasium.Wrapper):
    """r' = r − weight · 1[h(x') < 0] per step, x' = ``env.unwrapped.state`` after the step.

    Args:
        env: the training environment.
        barrier: the system's barrier h (unsafe where h < 0).
        weight: penalty per unsafe step (>= 0; 0 counts without changing the reward).
        counts: the run's shared counters (a fresh one if None).
        intervention: penalty per filter intervention, times its size in [0, 1] (>= 0).
    """

    def __init__(
        self,
        env: gymnasium.Env,
        barrier: BarrierSet,
        weight: float,
        counts: SafetyCounts | None = None,
        intervention: float = 0.0,
    ) -> None:
        super().__init__(env)
        for name, value in (("weight", weight), ("intervention", intervention)):
            if not value >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        self.barrier, self.weight, self.intervention = barrier, float(weight), float(intervention)
        self.counts = counts if counts is not None else SafetyCounts()
        box = env.action_space
        self._low, self._width = (
            np.asarray(box.low, dtype=np.float64),
            np.asarray(box.high - box.low, np.float64),
        )

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        h = float(barrier_value(self.barrier, self.env.unwrapped.state)[0])
        unsafe = h < 0.0
        self.counts.steps += 1
        if unsafe:
            self.counts.unsafe += 1
            self.counts.penalty += self.weight
            reward = float(reward) - self.weight
        if self.intervention and "applied_action" in info:
            proposed = np.clip(info["proposed_action"], self._low, self._low + self._width)
            cost = self.intervention * float(np.max(np.abs(info["applied_action"] - proposed) / self._width))
            self.counts.penalty += cost
            reward = float(reward) - cost
        return obs, reward, terminated, truncated, {**info, "h": h, "unsafe": unsafe}
