"""What a run of the Algorithm-3 loop (`experiments.tasks.safe_rl`) reports at its end: the artifacts
(episodes.csv, trajectories.csv, policy.pt, figures; an optimiser's inner progress in search.csv) and the
``summary/*`` metrics, whose names are declared here once (the sweep table and the report read them from here).

`Record` is what the loop has recorded by then: every iteration's row, the last evaluation, the data source and
the shield, and the true-system step counters.
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import pandas as pd
import torch

from experiments.tasks import plots
from experiments.tasks.context import Context, Recorder
from safelearn.agents import save_policy
from safelearn.agents.episodes import Evaluation, evaluate_policy
from safelearn.agents.sources import DataSource
from safelearn.exploration.qp_filter import QPFilter
from safelearn.models.oracle import OracleModel

# The final evaluation of the policy's mean action from the start grid (no learning).
EVAL_RETURN, EVAL_WORST_RETURN = "summary/eval_return", "summary/eval_worst_return"
EVAL_GOAL, EVAL_MIN_H, EVAL_MIN_STATE = "summary/eval_goal", "summary/eval_min_h", "summary/eval_min_state"
EVAL_SUCCESS, EVAL_SAFE_SUCCESS = "summary/eval_success", "summary/eval_safe_success"
EVAL_UNSAFE_VISITS, EVAL_UNSAFE_STARTS = "summary/eval_unsafe_visits", "summary/eval_unsafe_starts"
EVAL_STARTS, EVAL_STEPS = "summary/eval_starts", "summary/eval_steps"
EVAL_ORACLE_VIOLATIONS, EVAL_ORACLE_MAX_C = "summary/eval_oracle_violations", "summary/eval_oracle_max_c"
# The whole run: unsafe states while learning and exploring, the true-system data, the first (safe) success.
POLICY_UNSAFE_VISITS, EXPLORE_UNSAFE_VISITS = "summary/policy_unsafe_visits", "summary/explore_unsafe_visits"
TRUE_STEPS = "summary/true_steps"
TRUE_STEPS_TO_SUCCESS, TRUE_STEPS_TO_SAFE_SUCCESS = (
    "summary/true_steps_to_success",
    "summary/true_steps_to_safe_success",
)
SEARCH_CPU, LAM = (
    "summary/search_cpu",
    "summary/lam",
)  # CPU seconds of a policy search; the final λ (NaN: none)
# The final policy's ``policy/feasible`` from its optimiser's last search (CMA-ES: no violation of the constraint
# from any training start on the model; 1/0, NaN where the optimiser reports no such flag).
POLICY_FEASIBLE = "summary/policy_feasible"
POLICY_BEYOND_DATA = "summary/policy_beyond_data"
BEYOND_DATA_WARNING = 0.2  # a search whose policy spends more of its model steps beyond the data is warned of
# The final policy deployed behind the CBF-QP filter (``task.shield=qp_filter`` only).
SHIELDED_EVAL_RETURN, SHIELDED_EVAL_GOAL = "summary/shielded_eval_return", "summary/shielded_eval_goal"
SHIELDED_EVAL_SUCCESS = "summary/shielded_eval_success"
SHIELDED_EVAL_SAFE_SUCCESS = "summary/shielded_eval_safe_success"
SHIELDED_EVAL_UNSAFE_VISITS = "summary/shielded_eval_unsafe_visits"
SHIELDED_EVAL_MIN_H = "summary/shielded_eval_min_h"
SHIELD_REPAIRS, SHIELD_FALLBACKS = "summary/shield_repairs", "summary/shield_fallbacks"


@dataclass
class Record:
    """What one run of the loop has recorded: its context and task keys, the evaluation grid, the data source,
    the shield, every iteration's row (``episode`` and its metrics), the last evaluation, and the counters of
    true-system steps (exploration, evaluation) and unsafe exploration states, the search CPU and the true-system
    steps at the first (safe) success (NaN: none yet)."""

    ctx: Context
    params: dict[str, Any]
    starts: torch.Tensor = field(init=False)
    source: DataSource = field(init=False)
    shield: QPFilter | None = field(init=False)
    rows: list[dict[str, float]] = field(default_factory=list)
    explore_steps: int = 0
    eval_steps: int = 0
    explore_unsafe: int = 0
    search_cpu: float = 0.0
    first: dict[str, float] = field(default_factory=lambda: {"success": math.nan, "safe_success": math.nan})
    last_eval: Evaluation | None = None

    @property
    def true_steps(self) -> int:
        """True-system steps used as data: the policy's own (model-free) and safe exploration's."""
        return self.source.steps + self.explore_steps


def finish(record: Record, tracker: Recorder, title: str) -> dict[str, float]:
    """Artifacts (episodes.csv, trajectories.csv, policy.pt, figures) and the run's summary metrics."""
    ctx, params = record.ctx, record.params
    frame = pd.DataFrame(record.rows)
    tracker.log_text(frame.to_csv(index=False), "episodes.csv")
    trajectories = trajectory_frame(record.last_eval, params["trajectory_index"], ctx.env.dt)
    tracker.log_text(trajectories.to_csv(index=False), "trajectories.csv")
    if ctx.optimizer.history:
        tracker.log_text(pd.DataFrame(ctx.optimizer.history).to_csv(index=False), "search.csv")
    buffer = io.BytesIO()
    lam = ctx.optimizer.lam
    metadata = {"seed": ctx.seed, "optimizer": type(ctx.optimizer).__name__, "lam": lam}
    save_policy(buffer, ctx.optimizer.policy, ctx.optimizer.policy.features, metadata)
    tracker.log_bytes(buffer.getvalue(), "policy.pt")
    shielded = deployed(record, tracker) if record.shield is not None else {}  # counts its eval steps too
    summary = _summary(record, lam) | oracle_check(ctx, record.last_eval) | shielded
    tracker.log_metrics(summary)  # before any figure is drawn
    warn_if_infeasible(record.rows)
    warn_if_beyond_data(record.rows)
    geometry = ctx.config["env"].get("geometry", {}).get("trajectory", {})
    curves = plots.return_curves({"eval (mean action)": [frame]}, "eval/return", title)
    tracker.log_figure(curves, "returns.png")
    paths = {f"seed {ctx.seed}": [trajectories]}
    figure = plots.trajectories(paths, ctx.env, params["trajectory_index"], geometry, title)
    tracker.log_figure(figure, "trajectory.png")
    return summary


def _summary(record: Record, lam: float | None) -> dict[str, float]:
    """The final evaluation's row and the run's counters as ``summary/*`` metrics."""
    final, last = record.rows[-1], _last_search(record.rows)
    return {
        EVAL_RETURN: final["eval/return"],
        EVAL_WORST_RETURN: final["eval/worst_return"],
        EVAL_GOAL: final["eval/goal"],
        EVAL_SUCCESS: final["eval/success"],
        EVAL_SAFE_SUCCESS: final["eval/safe_success"],
        EVAL_MIN_H: final["eval/min_h"],
        EVAL_MIN_STATE: final["eval/min_state"],
        EVAL_UNSAFE_VISITS: final["eval/unsafe_visits"],
        EVAL_UNSAFE_STARTS: final["eval/unsafe_starts"],
        EVAL_STARTS: float(len(record.starts)),
        POLICY_UNSAFE_VISITS: float(record.source.unsafe_visits),
        EXPLORE_UNSAFE_VISITS: float(record.explore_unsafe),
        TRUE_STEPS: float(record.true_steps),
        TRUE_STEPS_TO_SUCCESS: record.first["success"],
        TRUE_STEPS_TO_SAFE_SUCCESS: record.first["safe_success"],
        EVAL_STEPS: float(record.eval_steps),
        SEARCH_CPU: record.search_cpu,
        LAM: math.nan if lam is None else lam,
        POLICY_FEASIBLE: last.get("policy/feasible", math.nan),
        POLICY_BEYOND_DATA: last.get("policy/beyond_data", math.nan),
    }


def _last_search(rows: list[dict[str, float]]) -> dict[str, float]:
    """The row of the last iteration whose optimiser reported ``policy/feasible`` (a search ran), or {}."""
    return next((row for row in reversed(rows) if "policy/feasible" in row), {})


def warn_if_infeasible(rows: list[dict[str, float]]) -> None:
    """Warn when the last policy search found no candidate that kept the constraint from every training start on
    the model: the final policy is then the least-violating candidate, which the model does not certify."""
    last = _last_search(rows)
    if last.get("policy/feasible", 1.0) != 0.0:
        return
    warnings.warn(
        f"the policy search of iteration {last['episode']:g} found no candidate that keeps its constraint "
        f"(optimizer.constraint) from every training start on the model (violation "
        f"{last.get('policy/violation', math.nan):.3g}): the final policy is the least-violating one, not one the "
        "model certifies (summary/policy_feasible=0; a regulation task may need the affine policy class, README "
        "'A new system')",
        stacklevel=2,
    )


def warn_if_beyond_data(rows: list[dict[str, float]]) -> None:
    """Warn when the last search's policy spent more than `BEYOND_DATA_WARNING` of its model steps beyond the GP's
    data: there the model's mean is the prior mean (ẋ = 0 by default), and what the search found feasible there
    was extrapolation."""
    share = _last_search(rows).get("policy/beyond_data", math.nan)
    if not share > BEYOND_DATA_WARNING:
        return
    warnings.warn(
        f"the last policy search's policy spent {share:.0%} of its model steps beyond the GP's data (the "
        "posterior keeps over half of the prior's variance there, and its mean is the prior mean, by default "
        "ẋ = 0): the model cannot judge it there, so feasibility on the model may not hold on the system "
        "(summary/policy_beyond_data; optimizer.trust=0.5 keeps the search's rollouts where the GP has data, or "
        "give more seed data where the policy goes, or a state the data cover, e.g. an angle kept in range)",
        stacklevel=2,
    )


def oracle_check(ctx: Context, evaluation: Evaluation) -> dict[str, float]:
    """The chance constraint (3.7) under the oracle (true F, zero variance: c = ζ − CBC) along the evaluation's
    executed pairs: how many steps break it (c ≥ 0) and the largest c."""
    roll, env = evaluation.rollout, ctx.env
    c = ctx.constraint.values(
        OracleModel(env), env.barriers, roll.states[:-1][roll.alive], roll.actions[roll.alive]
    )
    return {
        EVAL_ORACLE_VIOLATIONS: float((c >= 0).sum()),
        EVAL_ORACLE_MAX_C: float(c.max()) if c.numel() else math.nan,
    }


def deployed(record: Record, tracker: Recorder) -> dict[str, float]:
    """The final policy deployed behind the CBF-QP filter: its summary metrics and shielded trajectories (its
    evaluation steps are counted in the record)."""
    ctx, params = record.ctx, record.params
    shielded = evaluate_policy(
        ctx.env, ctx.optimizer.policy, record.starts, ctx.horizon, record.shield, hold=params["success_hold"]
    )
    record.eval_steps += int(shielded.steps.sum())
    tracker.log_text(
        trajectory_frame(shielded, params["trajectory_index"], ctx.env.dt).to_csv(index=False),
        "trajectories_shielded.csv",
    )
    m = shielded.metrics(target=params["success_return"])
    return {
        SHIELDED_EVAL_RETURN: m["eval/return"],
        SHIELDED_EVAL_GOAL: m["eval/goal"],
        SHIELDED_EVAL_SUCCESS: m["eval/success"],
        SHIELDED_EVAL_SAFE_SUCCESS: m["eval/safe_success"],
        SHIELDED_EVAL_UNSAFE_VISITS: m["eval/unsafe_visits"],
        SHIELDED_EVAL_MIN_H: m["eval/min_h"],
        SHIELD_REPAIRS: m["eval/shield_repairs"],
        SHIELD_FALLBACKS: m["eval/shield_fallbacks"],
    }


def trajectory_frame(result: Evaluation | None, index: int, dt: float) -> pd.DataFrame:
    """Long-format trajectories of an evaluation: start, step, time, state (the plotted coordinate), and, for a
    system of more than two states, every coordinate as x0, x1, ... and the applied inputs as u0, u1, ... (NaN at
    the last state; the figure's further panels)."""
    if result is None:
        return pd.DataFrame(columns=["start", "step", "time", "state"])
    roll = result.rollout
    valid = torch.cat([torch.ones_like(roll.alive[:1]), roll.alive], 0)  # (T+1, b)
    n, m = roll.states.shape[-1], roll.actions.shape[-1]
    rows = []
    for b in range(roll.states.shape[1]):
        T = int(valid[:, b].sum())
        for t in range(T):
            row = {"start": b, "step": t, "time": t * dt, "state": float(roll.states[t, b, index])}
            if n > 2:
                row |= {f"x{k}": float(v) for k, v in enumerate(roll.states[t, b].tolist())}
                action = roll.actions[t, b].tolist() if t < roll.actions.shape[0] else [math.nan] * m
                row |= {f"u{k}": float(v) for k, v in enumerate(action)}
            rows.append(row)
    return pd.DataFrame(rows)
