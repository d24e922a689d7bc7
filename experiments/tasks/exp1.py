"""Experiment 1 (thesis 4.5): safe exploration on Mountain Car, verified on a fixed set of state–action pairs.

Tasks (each ``task(ctx, tracker) -> metrics``; ``assemble_*`` turn a multirun's children into the parent's tables):
- `table_row`: one row of Table 4.3 (ζ sweep, p = 0.95) or 4.4 (p sweep, ζ = 0.1): fit the GP once on the seed
  data ("one GP regression pass"), verify all pairs, count the four outcomes of figure 4.5 as percentages of all
  pairs, by the next-state label h(x') ≥ 0 and by the oracle label CBC⁽ʳ⁾(x, u) > ζ; calibration over the
  admitted pairs.
- `episodic`: figure 4.6: episodes of safe exploration (Algorithm 3, or 4 with the QP filter) from start states
  uniform in [`explore_low`, `explore_high`], the GP refit on all gathered data after each episode (line 16),
  verification of the fixed set each episode, per-class ratios.
  Swept over ``explorer=random,ucb,qp_filter`` it gives the explorer comparison.

The fixed pair set: `n_pairs` steps of a randomized policy (actions uniform in [`policy_low`, `policy_high`], held
for `hold` steps) on the true system, in segments of `segment` steps started uniformly in the box
[`start_low`, `start_high`], which straddles the unsafe boundary x1 = −0.8 so that the trajectories cross it (the
thesis had 57% unsafe pairs by the next-state label).
The seed data: `n_init` transitions of a uniform random policy started in the safe box [`init_low`, `init_high`],
keeping only transitions whose states stay safe (a safely gathered prior data set).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import torch
from torch import Tensor
from tqdm import tqdm

from experiments.tasks import aggregate, checks, plots
from experiments.tasks.context import Context, Recorder, fit_metrics
from safelearn.data import PairSet, randomized_rollouts, seed_data
from safelearn.ecbf import true_cbc
from safelearn.envs.base import ControlAffineEnv
from safelearn.loop import ON_INFEASIBLE, Exploration, explore_episode
from safelearn.metrics import CLASSES, Calibration, Confusion, model_error, namespaced
from safelearn.models.oracle import OracleModel
from safelearn.safety import cbc_moments

# Thesis tables 4.3 and 4.4 (percent of all 500 pairs): reject safe, reject unsafe, admit unsafe, admit safe.
# The thesis has them for Mountain Car only; other systems get no thesis columns.
THESIS_TABLE_43 = {
    0.01: (0.0, 9.8, 47.2, 43.0),
    0.1: (10.0, 57.0, 0.0, 33.0),
    1.0: (43.0, 57.0, 0.0, 0.0),
    10.0: (43.0, 57.0, 0.0, 0.0),
}
THESIS_TABLE_44 = {
    0.99: (10.0, 57.0, 0.0, 33.0),
    0.95: (10.0, 57.0, 0.0, 33.0),
    0.8: (10.0, 57.0, 0.0, 33.0),
}
THESIS = {"MountainCarEnv": {"zeta": THESIS_TABLE_43, "p": THESIS_TABLE_44}}


def check_params(params: dict[str, Any], ctx: Context) -> None:
    """Every task key of `table_row` and `episodic`, against the system, before any run exists."""
    env = ctx.env
    for key in ("n_pairs", "n_init", "segment", "hold"):
        checks.integer(params, key)
    checks.box(params, "start_low", "start_high", env.n)
    checks.box(params, "policy_low", "policy_high", env.m)
    checks.flag(params, "safe_starts")
    checks.safe_box(env, params, "init_low", "init_high")
    if "explore_low" in params:  # the episodic task
        checks.integer(params, "patience", optional=True)
        checks.choice(params, "on_infeasible", ON_INFEASIBLE)
        checks.choice(params, "start_check", checks.START_CHECKS)
        checks.safe_box(env, params, "explore_low", "explore_high")
        checks.invariant_box(env, params, "explore_low", "explore_high", "start_check")


SEED_DATA = ("n_init", "init_low", "init_high", "segment", "hold")  # the task keys of `seed_data`


def pair_set(env: ControlAffineEnv, params: dict[str, Any], seed: int) -> PairSet:
    return randomized_rollouts(
        env,
        params["n_pairs"],
        params["start_low"],
        params["start_high"],
        params["segment"],
        params["hold"],
        seed,
        policy_low=params["policy_low"],
        policy_high=params["policy_high"],
        safe_start=params["safe_starts"],
    )


class Labels(NamedTuple):
    """Ground truth of each pair: the next state is safe (figure 4.5), the true CBC exceeds ζ, its value."""

    next_safe: Tensor
    cbc_safe: Tensor
    cbc: Tensor


def labels(env: ControlAffineEnv, pairs: PairSet, zeta: float) -> Labels:
    cbc = true_cbc(env.barrier, env.drift, env.gain, pairs.X, pairs.U)
    return Labels(env.is_safe(pairs.Xnext), cbc > zeta, cbc)


def evaluate(ctx: Context, model: Any, pairs: PairSet, truth: Labels) -> tuple[dict[str, float], Tensor]:
    """Verify every pair under the run's chance constraint; confusion (both labels, both normalisations) and
    calibration as flat metrics."""
    check = ctx.constraint.verify(model, ctx.env.barrier, pairs.X, pairs.U)
    _, var = cbc_moments(model, ctx.env.barrier, pairs.X, pairs.U)
    out: dict[str, float] = {"verify/failures": float(check.n_failed)}
    out["verify/cbc_std"] = float(var.clamp_min(0).sqrt().nanmean())  # posterior std of CBC on the pair set
    for name, label in (("next", truth.next_safe), ("cbc", truth.cbc_safe)):
        conf = Confusion.of(check.admit, label)
        out.update(namespaced(f"{name}/pct", conf.percent_of_all()))
        out.update(namespaced(f"{name}/ratio", conf.per_class()))
        out.update(namespaced(f"{name}/count", conf._asdict()))
    cal = Calibration.of(check.admit, truth.cbc, ctx.constraint)
    out.update(namespaced("calibration", {"admitted": cal.n_admitted, "violations": cal.n_violations}))
    out["calibration/rate"] = cal.rate
    out["calibration/allowed"] = cal.allowed
    return out, check.admit


def grid_error(ctx: Context, model: Any, params: dict[str, Any]) -> float:
    """RMSE of the posterior mean of vec F against the true F on a grid over the pair-set box."""
    low, high = params["start_low"], params["start_high"]
    axes = [torch.linspace(lo, hi, 25, dtype=torch.float64) for lo, hi in zip(low, high, strict=True)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(axes))
    return model_error(model.posterior(grid).M, ctx.env.dynamics(grid))


def _log_pairs(tracker: Any, pairs: PairSet, truth: Labels, admit: Tensor | None = None) -> None:
    frame = pairs.frame()
    frame["next_safe"] = truth.next_safe.numpy()
    frame["cbc_true"] = truth.cbc.numpy()
    if admit is not None:
        frame["admit"] = admit.numpy()
    tracker.log_text(frame.to_csv(index=False), "pairs.csv")


def table_row(ctx: Context, tracker: Any, **params: Any) -> dict[str, float]:
    """One row of Table 4.3/4.4 at the run's (p, ζ)."""
    pairs = pair_set(ctx.env, params, ctx.streams.integer("pairs"))
    truth = labels(ctx.env, pairs, ctx.constraint.zeta)
    data = seed_data(ctx.env, *(params[k] for k in SEED_DATA), ctx.streams.integer("seed_data"))
    model = ctx.model.fit(data.X, data.U, data.Xdot)  # one GP regression pass
    metrics, admit = evaluate(ctx, model, pairs, truth)
    metrics["model/rmse"] = grid_error(ctx, model, params)
    metrics.update(fit_metrics(model))
    metrics["data/n_init"] = float(len(data))
    metrics["pairs/unsafe_share"] = float((~truth.next_safe).double().mean())
    _log_pairs(tracker, pairs, truth, admit)
    oracle, _ = evaluate(ctx, OracleModel(ctx.env), pairs, truth)
    metrics.update({f"oracle/{k}": v for k, v in oracle.items() if k.startswith(("next/pct", "cbc/pct"))})
    title = f"{type(model).__name__}, p = {ctx.constraint.p:g}, ζ = {ctx.constraint.zeta:g}"
    tracker.log_figure(pair_figure(ctx.env, pairs, admit, truth.next_safe, title), "pairs.png")
    tracker.log_metrics(metrics)
    return metrics


def pair_figure(env: ControlAffineEnv, pairs: PairSet, admit: Tensor, safe: Tensor, title: str) -> Any:
    """The pair set in the state plane, coloured by outcome, with the unsafe region {h < 0} shaded."""
    X = pairs.X.numpy()
    pad = 0.05 * (X.max(0) - X.min(0))
    axes = [np.linspace(lo, hi, 200) for lo, hi in zip(X.min(0) - pad, X.max(0) + pad, strict=True)]
    g1, g2 = np.meshgrid(*axes)
    h = env.barrier.h(torch.as_tensor(np.stack([g1.ravel(), g2.ravel()], 1))).reshape(g1.shape).numpy()
    return plots.pair_outcomes(X, admit.numpy(), safe.numpy(), h, (g1, g2), title)


def episodic(ctx: Context, tracker: Any, **params: Any) -> dict[str, float]:
    """Figure 4.6: per-episode verification of the fixed set while the GP learns from safe exploration."""
    pairs = pair_set(ctx.env, params, ctx.streams.integer("pairs"))
    truth = labels(ctx.env, pairs, ctx.constraint.zeta)
    data = seed_data(ctx.env, *(params[k] for k in SEED_DATA), ctx.streams.integer("seed_data"))
    model = ctx.model.fit(data.X, data.U, data.Xdot)
    explorer = ctx.explorer
    rng = ctx.streams.numpy("explore_start")

    def start() -> np.ndarray:
        return rng.uniform(params["explore_low"], params["explore_high"])

    settings = Exploration(ctx.horizon, params["on_infeasible"], params["patience"], restart=start)
    rows = []
    stats = None
    totals = dict.fromkeys(
        ("unsafe_visits", "rejected", "attempts", "filtered", "infeasible", "failed", "restarts"), 0
    )
    desc = f"{type(ctx.env).__name__} {type(explorer).__name__}"
    for episode in tqdm(range(ctx.episodes + 1), desc=desc, unit="evaluation"):
        metrics, admit = evaluate(ctx, model, pairs, truth)
        metrics["model/rmse"] = grid_error(ctx, model, params)
        metrics.update(fit_metrics(model))
        metrics["data/points"] = float(len(data))
        if stats is not None:
            metrics.update(stats.metrics())
            metrics.update(namespaced("explorer", {k: float(v) for k, v in explorer.stats.items()}))
        tracker.log_metrics(metrics, step=episode)
        rows.append({"episode": episode, **metrics})
        if episode == ctx.episodes:
            continue  # the last evaluation: the loop and its progress bar end here
        explorer.reset_stats()
        gathered, stats = explore_episode(
            ctx.env,
            model,
            explorer,
            ctx.constraint,
            settings,
            seed=ctx.streams.integer("explore_reset", episode),
            x0=start(),
        )
        for key in totals:
            totals[key] += getattr(stats, key)
        data = data + gathered
        model = model.fit(data.X, data.U, data.Xdot)  # Algorithm 3, line 16
    frame = pd.DataFrame(rows)
    tracker.log_text(frame.to_csv(index=False), "episodes.csv")
    _log_pairs(tracker, pairs, truth, admit)  # admit: the final model's verification
    oracle, _ = evaluate(ctx, OracleModel(ctx.env), pairs, truth)
    knobs = f"p = {ctx.constraint.p:g}, ζ = {ctx.constraint.zeta:g}"
    title = f"{type(ctx.env).__name__}, {type(explorer).__name__}: {knobs}"
    figure = plots.confusion_curves(frame, title=title, reference=oracle["next/ratio/admit_safe"])
    tracker.log_figure(figure, "fig4_6.png")
    final = rows[-1]
    summary = {
        "summary/data_points": float(len(data)),
        "summary/unsafe_visits": float(totals["unsafe_visits"]),
        "summary/rejection_rate": totals["rejected"] / max(totals["attempts"], 1),
        "summary/qp_repairs": float(totals["filtered"]),
        "summary/qp_fallbacks": float(totals["infeasible"]),
        "summary/restarts": float(totals["restarts"]),
        "summary/failures": float(totals["failed"]),
        "summary/model_rmse": final["model/rmse"],
        "summary/admit_safe": final["next/ratio/admit_safe"],
        "summary/admit_unsafe": final["next/ratio/admit_unsafe"],
        "summary/admit_safe_oracle_label": final["cbc/ratio/admit_safe"],
        "summary/admit_unsafe_oracle_label": final["cbc/ratio/admit_unsafe"],
        "summary/calibration_rate": final["calibration/rate"],
    }
    tracker.log_metrics(summary)
    return summary


def _system(frame: pd.DataFrame) -> pd.Series:
    return frame["env._target_"].fillna("?").str.rsplit(".", n=1).str[-1]


def assemble_table(parent: Recorder, children: list[Any], ctx: Context | None) -> pd.DataFrame:
    """Tables 4.3/4.4 of a sweep over zeta or p (and seeds): per value, mean ± sd over the seeds of the four
    outcomes (percent of all pairs) by both labels, the share of safe pairs admitted, calibration; the thesis's
    row beside ours where the thesis has one for that system. CSV and markdown artifacts of the parent."""
    frame = aggregate.runs_frame(children, ["zeta", "p", "env._target_"])
    if frame.empty:
        return frame
    swept = "zeta" if frame["zeta"].nunique() > 1 or frame["p"].nunique() == 1 else "p"
    frame[swept] = frame[swept].astype(float)
    frame["system"] = _system(frame)
    by = [swept] + (["system"] if frame["system"].nunique() > 1 else [])
    frame["next/pct_of_safe"] = 100 * frame["next/ratio/admit_safe"]
    frame["cbc/pct_of_safe"] = 100 * frame["cbc/ratio/admit_safe"]
    frame["pairs/unsafe_pct"] = 100 * frame["pairs/unsafe_share"]
    metrics = {f"{cls} (ours)": f"next/pct/{cls}" for cls in CLASSES}
    metrics |= {f"{cls} (oracle label)": f"cbc/pct/{cls}" for cls in CLASSES}
    metrics |= {
        "safe admitted % (ours)": "next/pct_of_safe",
        "safe admitted % (oracle label)": "cbc/pct_of_safe",
        "unsafe pairs %": "pairs/unsafe_pct",
        "calibration rate": "calibration/rate",
        "1 - p": "calibration/allowed",
    }
    table = aggregate.over_seeds(frame, by, metrics)
    systems = table["system"] if "system" in table else [frame["system"].iloc[0]] * len(table)
    thesis = [
        THESIS.get(system, {}).get(swept, {}).get(round(v, 4))
        for system, v in zip(systems, table[swept], strict=True)
    ]
    if any(row is not None for row in thesis):
        for i, cls in enumerate(CLASSES):
            table[f"{cls} (thesis)"] = [np.nan if row is None else row[i] for row in thesis]
        table["safe admitted % (thesis)"] = [
            np.nan if row is None else 100 * row[3] / (row[0] + row[3]) if row[0] + row[3] else np.nan
            for row in thesis
        ]
    name = "table4_3" if swept == "zeta" else "table4_4"
    parent.log_text(table.to_csv(index=False), f"{name}.csv")
    parent.log_text(aggregate.markdown(table), f"{name}.md")
    return table


SUMMARY = (
    "data_points",
    "unsafe_visits",
    "rejection_rate",
    "qp_repairs",
    "qp_fallbacks",
    "restarts",
    "failures",
    "model_rmse",
    "admit_safe",
    "admit_unsafe",
    "admit_safe_oracle_label",
    "admit_unsafe_oracle_label",
    "calibration_rate",
)


def assemble_comparison(parent: Recorder, children: list[Any], ctx: Context | None) -> pd.DataFrame:
    """The explorer comparison of a sweep over explorers (and seeds): per explorer, mean ± sd over the seeds of
    every ``summary/*`` metric, as CSV and markdown artifacts of the parent."""
    frame = aggregate.runs_frame(children, ["explorer._target_", "env._target_"])
    if frame.empty:
        return frame
    frame["explorer"] = frame["explorer._target_"].str.rsplit(".", n=1).str[-1]
    frame["system"] = _system(frame)
    by = ["explorer"] + (["system"] if frame["system"].nunique() > 1 else [])
    table = aggregate.over_seeds(frame, by, {name: f"summary/{name}" for name in SUMMARY})
    parent.log_text(table.to_csv(index=False), "explorers.csv")
    parent.log_text(aggregate.markdown(table), "explorers.md")
    return table
