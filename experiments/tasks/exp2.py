"""Experiment 2 (thesis 4.6, figures 4.7–4.10): model-free safety-constrained policy optimisation.

The outer loop is `experiments.tasks.safe_rl.train` with the true system as the optimiser's data source
(``source: true_system``): per episode the optimiser improves the policy on the true system — the thesis's
actor-critic runs one policy episode with Algorithm 1's updates on the surrogate (3.13), the GP giving c⁽ʳ⁾
(3.7) only; with ``shield=qp_filter`` (beyond the thesis) the policy's actions pass the CBF-QP filter first —
then safe exploration gathers data D_true, the GP is refit and the policy is evaluated from the start grid.
"""

from __future__ import annotations

from typing import Any

import pandas as pd

from experiments.tasks import safe_rl, safe_rl_tables
from experiments.tasks.context import Context, Recorder


def check_params(params: dict[str, Any], ctx: Context) -> None:
    safe_rl.check_common(params, ctx)


def assemble(parent: Recorder, children: list[Any], ctx: Context) -> pd.DataFrame:
    """exp2.csv/exp2.md and the figures 4.7–4.10 of a sweep (per optimiser and λ over the seeds)."""
    return safe_rl_tables.assemble(parent, children, ctx, "exp2")
