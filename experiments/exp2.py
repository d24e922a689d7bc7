"""Experiment 2 (thesis 4.6, figures 4.7–4.10): model-free safety-constrained policy optimisation on the true system.

Per episode n (the model-free version of Algorithm 3):
(a) one policy episode of π_θ on the true system with Algorithm 1's updates on the surrogate r − λ·penalty(c⁽ʳ⁾)
    (3.13), the GP used only for c (`safelearn.agents.episodes.policy_episode`); with ``shield=qp_filter`` (beyond
    the thesis) the policy's actions pass through the CBF-QP filter first;
(b) the safe-exploration phase of Algorithm 3 (the configured explorer: verify-or-skip, or the QP filter) gathers
    data D_true on the true system; (c) the GP is refit on D_true (line 16);
(d) the current policy is evaluated on the true system with its mean action from fixed starts, without learning.
With ``multiplier=auto`` λ follows projected dual ascent on the policy episode's violation rate (share of steps
with c ≥ 0) against ``violation_budget``.
"""

from __future__ import annotations

from typing import Any

import pandas as pd
import torch
from tqdm import tqdm

from experiments import safe_rl
from experiments.runner import Context
from safelearn.agents.episodes import policy_episode


def check_params(params: dict[str, Any], ctx: Context) -> None:
    safe_rl.check_common(params, ctx)


def train(ctx: Context, tracker: Any, **params: Any) -> dict[str, float]:
    """Model-free Algorithm 3 with the policy trained on the true system (module docstring)."""
    session = safe_rl.Session(ctx, params)
    generator = torch.Generator().manual_seed(ctx.seed + 3)
    name = type(ctx.env).__name__
    session.log_episode(tracker, 0, session.evaluate() | session.model_metrics())  # the initial policy
    for episode in tqdm(range(1, ctx.episodes + 1), desc=f"exp2 {name}", unit="episode"):
        run = policy_episode(
            ctx.env,
            ctx.optimizer,
            ctx.model,
            p=ctx.p,
            zeta=ctx.zeta,
            bound=ctx.bound,
            lam=session.lam,
            horizon=ctx.horizon,
            generator=generator,
            seed=ctx.seed * 1000 + episode,
            shield=session.shield,
        )
        session.steps["policy"] += run.steps
        session.policy_unsafe += run.unsafe_visits
        metrics = run.metrics("policy")
        metrics |= session.explore_and_refit(episode)
        metrics |= session.evaluate()
        session.multiplier.update(run.violations / max(run.steps, 1))
        session.log_episode(tracker, episode, metrics)
    title = f"{name}, λ = {ctx.lam:g}, p = {ctx.p:g}, ζ = {ctx.zeta:g}, seed {ctx.seed}"
    return session.finish(tracker, title)


def assemble(parent: Any, children: list[Any], config: dict[str, Any]) -> pd.DataFrame:
    """exp2.csv/exp2.md and the figures 4.7–4.10 of a sweep (per λ over the seeds)."""
    return safe_rl.assemble(parent, children, config, "exp2")
