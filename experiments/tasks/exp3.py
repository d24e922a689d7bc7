"""Experiment 3 (thesis 4.7, figures 4.11–4.16): model-based safety-constrained policy optimisation on the GP.

The outer loop is `experiments.tasks.safe_rl.train` with the learned model as the optimiser's data source
(``source: model``, `safelearn.agents.sources.LearnedModel`): per iteration the optimiser improves the policy on
GP rollouts (posterior mean or matrix-normal draws, ``rollout``; from the initial-state distribution or branched
from visited true states, ``rollout_starts``) with c⁽ʳ⁾ (3.7) of every model pair (Algorithm 3, lines 2–5), then
safe exploration on the true system and the GP refit (lines 6–16); the policy is evaluated on the true system
from the start grid and its model rollout compared with the true trajectory over ``error_steps`` steps
(``model/rollout_error``). The policy never acts on the true system while it learns, so ``true_steps`` is the
exploration data alone.
"""

from __future__ import annotations

from typing import Any

import pandas as pd

from experiments.tasks import safe_rl, safe_rl_tables
from experiments.tasks.context import Context, Recorder


def check_params(params: dict[str, Any], ctx: Context) -> None:
    safe_rl.check_common(params, ctx)


def assemble(parent: Recorder, children: list[Any], ctx: Context) -> pd.DataFrame:
    """exp3.csv/exp3.md and the figures 4.11–4.16 of a sweep (per optimiser and λ over the seeds)."""
    return safe_rl_tables.assemble(parent, children, ctx, "exp3")
