"""Task ``rollout``: the explorer's actions applied unverified to the true system (issue 2's first end-to-end run).

Per episode it logs the return, the number of steps, whether the goal was reached and the unsafe-state visits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from experiments.tasks.context import Context, Recorder
from experiments.tasks.params import TaskConfig


@dataclass
class RolloutTask(TaskConfig):
    """The rollout task has no keys of its own (conf/task/rollout.yaml)."""


def run(ctx: Context, tracker: Recorder) -> dict[str, float]:
    """Roll out ``ctx.episodes`` episodes of at most ``ctx.horizon`` steps; return the mean metrics."""
    env, explorer = ctx.env, ctx.explorer
    totals: dict[str, list[float]] = {"return": [], "steps": [], "goal": [], "unsafe_visits": []}
    for episode in tqdm(range(ctx.episodes), desc="rollout", unit="episode"):
        obs, _ = env.reset(seed=ctx.streams.integer("episode", episode))
        ret, steps, goal, unsafe = 0.0, 0, False, 0
        for _ in range(ctx.horizon):
            u = explorer.propose(torch.as_tensor(obs, dtype=torch.float64)).u
            obs, reward, terminated, _, info = env.step(u.numpy().astype(env.action_space.dtype))
            ret += float(reward)
            steps += 1
            unsafe += not info["safe"]
            if terminated:
                goal = info["goal"]
                break
        values = {"return": ret, "steps": steps, "goal": float(goal), "unsafe_visits": unsafe}
        tracker.log_metrics({f"rollout/{k}": v for k, v in values.items()}, step=episode)
        for k, v in values.items():
            totals[k].append(v)
    summary = {f"rollout/mean_{k}": float(np.mean(v)) for k, v in totals.items()}
    tracker.log_metrics(summary)
    return summary
