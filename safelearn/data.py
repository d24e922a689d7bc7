"""The data of safe learning: GP transitions, verification pairs, and the randomized rollouts that produce them.

- `Transitions` (X, U, Ẋ): what the GP is fitted on, ẋ the forward finite difference (x' − x)/dt (thesis 3.5).
- `PairSet` (X, U, X'): state–action pairs with the true next state, Experiment 1's fixed verification set.
- `randomized_rollouts`: steps of a randomized policy on the true system (segments from a start box, actions
  uniform in a box, each held for some steps), skipping clipped transitions and, on request, transitions from or
  into unsafe states: the pair set and the safely gathered seed data (`seed_data`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd
import torch
from torch import Tensor

from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError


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


class PairSet(NamedTuple):
    """The fixed verification set: states X (N, n), actions U (N, m), true next states Xnext (N, n)."""

    X: Tensor
    U: Tensor
    Xnext: Tensor

    def transitions(self, dt: float) -> Transitions:
        """The pairs as GP data: ẋ = (x' − x)/dt."""
        return Transitions(self.X, self.U, (self.Xnext - self.X) / dt)

    def frame(self) -> pd.DataFrame:
        n, m = self.X.shape[1], self.U.shape[1]
        data = torch.cat([self.X, self.U, self.Xnext], dim=1).numpy()
        cols = [f"x{i + 1}" for i in range(n)] + [f"u{j + 1}" for j in range(m)]
        cols += [f"next_x{i + 1}" for i in range(n)]
        return pd.DataFrame(data, columns=cols)


def randomized_rollouts(
    env: ControlAffineEnv,
    n_steps: int,
    start_low: Sequence[float],
    start_high: Sequence[float],
    segment: int,
    hold: int,
    seed: int,
    policy_low: Sequence[float] | None = None,
    policy_high: Sequence[float] | None = None,
    safe_start: bool = False,
    safe_next: bool = False,
) -> PairSet:
    """Steps of a randomized policy on the true system: segments of ``segment`` steps from starts uniform in
    [start_low, start_high], actions uniform in [policy_low, policy_high] (default: the action box), each held
    for ``hold`` steps; clipped transitions are skipped, and so are transitions from an unsafe state
    (``safe_start``) or into one (``safe_next``) (seeded, reproducible)."""
    rng = np.random.default_rng(seed)
    low, high = np.asarray(start_low, dtype=np.float64), np.asarray(start_high, dtype=np.float64)
    if low.shape != (env.n,) or high.shape != (env.n,) or np.any(low > high):
        raise ArgumentError(f"start box must be two length-{env.n} lists with low <= high, got {low}, {high}")
    u_low = env.action_low if policy_low is None else np.asarray(policy_low, dtype=np.float64)
    u_high = env.action_high if policy_high is None else np.asarray(policy_high, dtype=np.float64)
    if u_low.shape != (env.m,) or u_high.shape != (env.m,) or np.any(u_low > u_high):
        raise ArgumentError(
            f"policy box must be two length-{env.m} lists with low <= high, got {u_low}, {u_high}"
        )
    X, U, Xn = [], [], []
    count, segments, max_segments = 0, 0, 20 * (n_steps // segment + 1)
    while count < n_steps:
        segments += 1
        if segments > max_segments:
            raise RuntimeError(
                f"gathered only {count} of {n_steps} usable transitions in {max_segments} segments: the start "
                "box or the policy drives almost every step into a state limit (or out of the safe set)"
            )
        x = torch.as_tensor(rng.uniform(low, high), dtype=torch.float64)[None]
        u = None
        for t in range(segment):
            if t % hold == 0:
                u = torch.as_tensor(rng.uniform(u_low, u_high), dtype=torch.float64)[None]
            step = env.transition(x, u)
            keep = not bool(step.clipped[0])
            keep = keep and (not safe_start or bool(env.is_safe(x)[0]))
            keep = keep and (not safe_next or bool(env.is_safe(step.state)[0]))
            if keep:
                X.append(x[0])
                U.append(step.action[0])
                Xn.append(step.state[0])
                count += 1
                if count == n_steps:
                    break
            x = step.state
    return PairSet(torch.stack(X), torch.stack(U), torch.stack(Xn))


def seed_data(
    env: ControlAffineEnv,
    n: int,
    low: Sequence[float],
    high: Sequence[float],
    segment: int,
    hold: int,
    seed: int,
) -> Transitions:
    """The safely gathered prior data set the GP is first fitted on: ``n`` transitions of a uniform random policy
    (actions held ``hold`` steps) in segments from the box [low, high], safe states only."""
    pairs = randomized_rollouts(env, n, low, high, segment, hold, seed, safe_start=True, safe_next=True)
    return pairs.transitions(env.dt)
