"""The unsafe set as a cost on a training environment, and the counters of what it did.

`SafetyCost` wraps one gymnasium environment whose ``unwrapped.state`` is the system state x (gymnasium's
MountainCarContinuous and every safelearn system). After each step it evaluates the system's barrier at the next
state; a step into h(x') < 0 is an unsafe visit, counted in a `SafetyCounts` shared by the wrappers of one
training run (SB3's DummyVecEnv steps them in one process), and its reward becomes r − weight (variant
"penalty"; weight 0 is the unconstrained variant, which counts the same way).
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
    """

    def __init__(
        self, env: gymnasium.Env, barrier: BarrierSet, weight: float, counts: SafetyCounts | None = None
    ) -> None:
        super().__init__(env)
        if not weight >= 0.0:
            raise ValueError(f"weight must be >= 0, got {weight!r}")
        self.barrier, self.weight = barrier, float(weight)
        self.counts = counts if counts is not None else SafetyCounts()

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        h = float(barrier_value(self.barrier, self.env.unwrapped.state)[0])
        unsafe = h < 0.0
        self.counts.steps += 1
        if unsafe:
            self.counts.unsafe += 1
            self.counts.penalty += self.weight
            reward = float(reward) - self.weight
        return obs, reward, terminated, truncated, {**info, "h": h, "unsafe": unsafe}
