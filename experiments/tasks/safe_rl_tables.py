"""The sweep table of Experiments 2-3 and its figures: per group (optimiser, λ, any other swept knob), each
summary metric of `experiments.tasks.safe_rl_summary` over the seeds, in a column declared here once as a
`Column` (its label in the table, the metric it is the mean of); the report reads the same constants.
No column is a time: a table is a function of the configs, the seeds and the code, so a rerun writes the same
bytes (the report states the times beside it, `experiments.report.rl.timing`).
"""

from __future__ import annotations

import io
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from experiments.tasks import aggregate, plots
from experiments.tasks import safe_rl_summary as s
from experiments.tasks.context import Context, Recorder


class Column(NamedTuple):
    """A column of the sweep table: its label (results/<stem>.csv, the markdown) and the child runs' metric."""

    label: str
    metric: str


SUCCESS_PREFIX, SUCCESS_SUFFIX = "seeds reaching ", " from every start"


def success(target: float | None, hold: int | None = None) -> Column:
    """The seeds whose final policy succeeds from every start (a count): the goal (held over the last ``hold``
    steps, for a goal to keep), or a return >= ``target``."""
    what = "the goal" if hold is None else f"the goal held over the last {hold} steps"
    what = what if target is None else f"eval return ≥ {target:g}"
    return Column(f"{SUCCESS_PREFIX}{what}{SUCCESS_SUFFIX}", s.EVAL_SUCCESS)


SAFELY = Column("seeds reaching it safely", s.EVAL_SAFE_SUCCESS)  # a count
GOAL_SHARE = Column("share of starts reaching the goal", s.EVAL_GOAL)  # only where success is the goal
EVAL_RETURN = Column("eval return", s.EVAL_RETURN)
WORST_RETURN = Column("worst start's return", s.EVAL_WORST_RETURN)
MIN_STATE = Column("eval min state", s.EVAL_MIN_STATE)
EVAL_UNSAFE = Column("eval unsafe visits", s.EVAL_UNSAFE_VISITS)
ORACLE_VIOLATIONS = Column("oracle c ≥ 0 steps in eval", s.EVAL_ORACLE_VIOLATIONS)
TRAINING_UNSAFE = Column("training unsafe visits", s.POLICY_UNSAFE_VISITS)
EXPLORATION_UNSAFE = Column("exploration unsafe visits", s.EXPLORE_UNSAFE_VISITS)
TRUE_STEPS = Column("true steps", s.TRUE_STEPS)
TO_SUCCESS = Column("true steps to first success", s.TRUE_STEPS_TO_SUCCESS)
TO_SAFE_SUCCESS = Column("true steps to first safe success", s.TRUE_STEPS_TO_SAFE_SUCCESS)
FINAL_LAM = Column("final λ", s.LAM)
# Only where the sweep evaluated the final policy behind the CBF-QP filter (task.shield=qp_filter).
SHIELDED_SAFE = Column("shielded: seeds without an unsafe state", "shielded_safe")  # a count
SHIELDED_RETURN = Column("shielded eval return", s.SHIELDED_EVAL_RETURN)
SHIELDED_UNSAFE = Column("shielded eval unsafe visits", s.SHIELDED_EVAL_UNSAFE_VISITS)
SHIELD_REPAIRS = Column("shield repairs", s.SHIELD_REPAIRS)
SHIELD_FALLBACKS = Column("shield fallbacks", s.SHIELD_FALLBACKS)

GROUPS = [  # the params a sweep's rows are grouped by, where they differ across its runs (optimizer, lam: always)
    "optimizer._target_",
    "lam",
    "optimizer.constraint",
    "optimizer.penalty",
    "optimizer.actor_lr",
    "optimizer.multiplier",
    "task.shield",
    "task.rollout",
    "env._target_",
]


def columns(frame: pd.DataFrame, target: float | None, hold: int | None = None) -> list[Column]:
    """The table's columns for a sweep whose runs are ``frame`` (`aggregate.runs_frame`), in order."""
    out = [success(target, hold), SAFELY] + ([GOAL_SHARE] if target is None else [])
    out += [EVAL_RETURN, WORST_RETURN, MIN_STATE, EVAL_UNSAFE, ORACLE_VIOLATIONS, TRAINING_UNSAFE]
    out += [EXPLORATION_UNSAFE, TRUE_STEPS, TO_SUCCESS, TO_SAFE_SUCCESS, FINAL_LAM]
    if s.SHIELDED_EVAL_RETURN in frame.columns:  # task.shield: the final policy behind the filter
        out += [SHIELDED_SAFE, SHIELDED_RETURN, SHIELDED_UNSAFE, SHIELD_REPAIRS, SHIELD_FALLBACKS]
    return out


def assemble(parent: Recorder, children: list[Any], ctx: Context, name: str) -> pd.DataFrame:
    """The sweep's table (per optimiser, λ and any other swept knob) over seeds, and its return/trajectory
    figures. Success is counted as the runs record it (`safe_rl_summary.EVAL_SUCCESS`, ``…SAFE_SUCCESS``)."""
    frame = aggregate.runs_frame(children, GROUPS)
    if frame.empty:
        return frame
    frame["optimizer"] = frame.pop("optimizer._target_").map(lambda t: str(t).rsplit(".", 1)[-1])
    frame["lam"] = frame["lam"].astype(float)
    by = ["optimizer", "lam"] + [k for k in GROUPS[2:] if frame[k].nunique(dropna=False) > 1]
    shown = columns(frame, ctx.config["task"].get("success_return"), ctx.config["task"].get("success_hold"))
    if SHIELDED_SAFE in shown:
        frame[SHIELDED_SAFE.metric] = (frame[s.SHIELDED_EVAL_UNSAFE_VISITS] == 0).astype(float)
    table = aggregate.over_seeds(frame, by, {c.label: c.metric for c in shown})
    for column in (c for c in shown if c in (shown[0], SAFELY, SHIELDED_SAFE)):
        table[column.label] = table[column.label] * table["n_seeds"]  # counts, not shares
        table[f"{column.label} sd"] = np.nan
    parent.log_text(table.to_csv(index=False), f"{name}.csv")
    parent.log_text(aggregate.markdown(table), f"{name}.md")
    _sweep_figures(parent, children, ctx, by, name)
    return table


def _group_label(params: dict[str, str], by: list[str]) -> str:
    values = {"optimizer": str(params.get("optimizer._target_", "")).rsplit(".", 1)[-1], **params}
    return ", ".join(
        f"{'λ' if k == 'lam' else k.split('.')[-1]} = {values.get(k)}" for k in by if k in values
    )


def _sweep_figures(parent: Recorder, children: list[Any], ctx: Context, by: list[str], name: str) -> None:
    """Episodic returns (mean and band over seeds per group) and each seed's final trajectory per group, also
    behind the CBF-QP filter where the runs evaluated it (``task.shield``)."""
    curves: dict[str, list[pd.DataFrame]] = {}
    paths: dict[str, dict[str, pd.DataFrame]] = {}
    for child in children:
        if child.info.status != "FINISHED":
            continue
        label = _group_label(child.data.params, by)
        seed = f"seed {child.data.params.get('seed')}"
        curves.setdefault(label, []).append(_artifact_frame(parent, child, "episodes.csv"))
        paths.setdefault(label, {})[seed] = _artifact_frame(parent, child, "trajectories.csv")
        if s.SHIELDED_EVAL_RETURN in child.data.metrics:
            shielded = f"{label}, behind the CBF-QP filter"
            paths.setdefault(shielded, {})[seed] = _artifact_frame(parent, child, "trajectories_shielded.csv")
    env = ctx.env
    geometry = ctx.config["env"].get("geometry", {}).get("trajectory", {})
    index = int(ctx.config["task"]["trajectory_index"])
    title = f"{name}: {type(env).__name__}"
    parent.log_figure(plots.return_curves(curves, "eval/return", title), f"{name}_returns.png")
    parent.log_figure(plots.return_curves(curves, "policy/return", title), f"{name}_training_returns.png")
    for i, (label, by_seed) in enumerate(sorted(paths.items())):
        figure = plots.trajectories(
            {k: [v] for k, v in by_seed.items()}, env, index, geometry, f"{title}, {label}"
        )
        parent.log_figure(figure, f"{name}_trajectories_{i}.png")
        parent.log_text(label, f"{name}_trajectories_{i}.txt")


def _artifact_frame(parent: Recorder, child: Any, artifact: str) -> pd.DataFrame:
    return pd.read_csv(io.StringIO(parent.read_text(child.info.run_id, artifact)))
