"""Experiment 3 (thesis 4.7, figures 4.11–4.16): model-based safety-constrained policy optimisation on the GP.

Per iteration n (Algorithm 3/4 in full):
(lines 2–5) ``rollouts`` rollouts of π_{θ,n−1} on the GP (posterior mean or matrix-normal draws, ``rollout``),
    from the initial-state distribution (the thesis) or branched from states visited on the true system
    (``rollout_starts: branch``), c⁽ʳ⁾ for every model pair, and the actor-critic updates on the surrogate (3.13)
    (`safelearn.agents.model_based.model_policy_update`);
(lines 6–16) safe exploration on the true system with the configured explorer, and the GP refit on D_true;
then the policy's mean action is evaluated on the true system from fixed starts, as in Experiment 2, and the model
rollout from the same starts is compared with the true trajectory over 20 steps (``model/rollout_error``).
True-system steps are counted per use (exploration; evaluation separately): the policy never acts on the true
system while it learns, so ``true_steps`` is the exploration data alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from experiments import checks, safe_rl
from experiments.runner import Context
from safelearn.agents.model_based import model_policy_update
from safelearn.models.rollout import MODES, rollout_error

ROLLOUT_STARTS = ("initial", "branch")


def check_params(params: dict[str, Any], ctx: Context) -> None:
    safe_rl.check_common(params, ctx)
    for key in ("rollouts", "epochs", "error_steps"):
        checks.integer(params, key)
    checks.integer(params, "model_horizon", optional=True)
    checks.choice(params, "rollout", MODES)
    checks.choice(params, "rollout_starts", ROLLOUT_STARTS)


def rollout_starts(
    ctx: Context, session: safe_rl.Session, params: dict[str, Any], rng: np.random.Generator
) -> torch.Tensor:
    """The b start states of the model rollouts: draws of the initial-state distribution, or visited true states."""
    b = params["rollouts"]
    if params["rollout_starts"] == "branch":
        return session.data.X[torch.as_tensor(rng.integers(0, len(session.data), size=b))]
    return torch.as_tensor(
        np.stack([ctx.env.sample_initial_state(rng) for _ in range(b)]), dtype=torch.float64
    )


def train(ctx: Context, tracker: Any, **params: Any) -> dict[str, float]:
    """Model-based Algorithm 3 (module docstring)."""
    session = safe_rl.Session(ctx, params)
    generator = torch.Generator().manual_seed(ctx.seed + 3)
    rng = np.random.default_rng(ctx.seed + 4)
    horizon = params["model_horizon"] or ctx.horizon
    name = type(ctx.env).__name__
    actor = ctx.optimizer.actor

    def error() -> float:
        return rollout_error(
            ctx.model, ctx.env, actor.mean_action, session.starts, steps=params["error_steps"]
        )

    session.log_episode(
        tracker, 0, session.evaluate() | session.model_metrics() | {"model/rollout_error": error()}
    )
    for iteration in tqdm(range(1, ctx.episodes + 1), desc=f"exp3 {name}", unit="iteration"):
        update = model_policy_update(  # lines 2-5
            ctx.optimizer,
            ctx.model,
            ctx.env,
            rollout_starts(ctx, session, params, rng),
            horizon=horizon,
            p=ctx.p,
            zeta=ctx.zeta,
            bound=ctx.bound,
            lam=session.lam,
            generator=generator,
            mode=params["rollout"],
            epochs=params["epochs"],
        )
        metrics = update.metrics("policy")
        metrics |= session.explore_and_refit(iteration)  # lines 6-16
        metrics |= session.evaluate()
        metrics["model/rollout_error"] = error()
        session.multiplier.update(update.violation_rate)
        session.log_episode(tracker, iteration, metrics)
    title = f"{name} (model-based), λ = {ctx.lam:g}, p = {ctx.p:g}, ζ = {ctx.zeta:g}, seed {ctx.seed}"
    return session.finish(tracker, title)


def assemble(parent: Any, children: list[Any], config: dict[str, Any]) -> pd.DataFrame:
    """exp3.csv/exp3.md and the figures 4.11–4.16 of a sweep (per λ over the seeds)."""
    return safe_rl.assemble(parent, children, config, "exp3")
