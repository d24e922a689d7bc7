"""Experiment 1 (thesis 4.5): safe exploration on Mountain Car, verified on a fixed set of state–action pairs.

Tasks (each ``task(ctx, tracker, **params) -> metrics``, its params declared by `Exp1Task` / `EpisodicTask`; the
sweep tables are `experiments.tasks.exp1_tables`):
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

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pandas as pd
import torch
from omegaconf import MISSING
from torch import Tensor
from tqdm import tqdm

from experiments.tasks import checks, plots
from experiments.tasks.context import Context, Recorder, fit_metrics
from experiments.tasks.params import OnInfeasible, StartCheck, TaskConfig
from safelearn.data import PairSet, Transitions, randomized_rollouts, seed_data
from safelearn.ecbf import true_cbc
from safelearn.envs.base import ControlAffineEnv
from safelearn.loop import EpisodeStats, Exploration, explore_episode
from safelearn.metrics import Calibration, Confusion, model_error, namespaced
from safelearn.models.base import DynamicsModel
from safelearn.models.oracle import OracleModel


@dataclass
class Exp1Task(TaskConfig):
    """`table_row`'s keys (conf/task/exp1.yaml; the boxes come from the system's ``geometry``)."""

    n_pairs: int = MISSING
    start_low: list[float] = MISSING
    start_high: list[float] = MISSING
    policy_low: list[float] = MISSING
    policy_high: list[float] = MISSING
    segment: int = MISSING
    hold: int = MISSING
    safe_starts: bool = MISSING
    n_init: int = MISSING
    init_low: list[float] = MISSING
    init_high: list[float] = MISSING


@dataclass
class EpisodicTask(Exp1Task):
    """`episodic`'s keys (conf/task/exp1_episodic.yaml): `table_row`'s and the exploration's."""

    explore_low: list[float] = MISSING
    explore_high: list[float] = MISSING
    patience: int | None = MISSING
    on_infeasible: OnInfeasible = MISSING
    start_check: StartCheck = MISSING


# Metric names. Per pair set and label ("next": the next state's h >= 0, figure 4.5; "cbc": the oracle label, the
# true CBC > ζ) and outcome class: percent of all pairs and share of its class.
LABELS = ("next", "cbc")


def pct(label: str, cls: str) -> str:
    return f"{label}/pct/{cls}"


def ratio(label: str, cls: str) -> str:
    return f"{label}/ratio/{cls}"


CALIBRATION_RATE, CALIBRATION_ALLOWED = "calibration/rate", "calibration/allowed"
UNSAFE_SHARE = "pairs/unsafe_share"  # the share of unsafe pairs (next-state label) in the pair set

# What an episodic run reports: ``summary/<name>``, and the explorer comparison's column <name>.
DATA_POINTS, UNSAFE_VISITS, REJECTION_RATE = "data_points", "unsafe_visits", "rejection_rate"
QP_REPAIRS, QP_FALLBACKS, RESTARTS, FAILURES = "qp_repairs", "qp_fallbacks", "restarts", "failures"
MODEL_RMSE, CALIBRATION = "model_rmse", "calibration_rate"
ADMIT_SAFE, ADMIT_UNSAFE = "admit_safe", "admit_unsafe"
ADMIT_SAFE_ORACLE, ADMIT_UNSAFE_ORACLE = "admit_safe_oracle_label", "admit_unsafe_oracle_label"
SUMMARY = (
    DATA_POINTS,
    UNSAFE_VISITS,
    REJECTION_RATE,
    QP_REPAIRS,
    QP_FALLBACKS,
    RESTARTS,
    FAILURES,
    MODEL_RMSE,
    ADMIT_SAFE,
    ADMIT_UNSAFE,
    ADMIT_SAFE_ORACLE,
    ADMIT_UNSAFE_ORACLE,
    CALIBRATION,
)
EXPLORE_TOTALS = ("unsafe_visits", "rejected", "attempts", "filtered", "infeasible", "failed", "restarts")


def check_params(params: dict[str, Any], ctx: Context) -> None:
    """Every task key of `table_row` and `episodic`, against the system, before any run exists (the schema has
    checked the types)."""
    env = ctx.env
    for key in ("n_pairs", "n_init", "segment", "hold"):
        checks.integer(params, key)
    checks.box(params, "start_low", "start_high", env.n)
    checks.box(params, "policy_low", "policy_high", env.m)
    checks.safe_box(env, params, "init_low", "init_high")
    if "explore_low" in params:  # the episodic task
        checks.integer(params, "patience", optional=True)
        checks.safe_box(env, params, "explore_low", "explore_high")
        checks.invariant_box(env, params, "explore_low", "explore_high", "start_check")


SEED_DATA = ("n_init", "init_low", "init_high", "segment", "hold")  # the task keys of `seed_data`


def prior_data(env: ControlAffineEnv, params: dict[str, Any], seed: int) -> Transitions:
    """The safely gathered seed data of the task (`safelearn.data.seed_data` with the task's keys)."""
    return seed_data(env, *(params[k] for k in SEED_DATA), seed)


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
    """Ground truth of each pair: the next state is safe (figure 4.5: every barrier h_j(x') >= 0), the true CBC of
    every barrier exceeds ζ, and the smallest true CBC over the barriers (a pair is unsafe if any barrier is)."""

    next_safe: Tensor
    cbc_safe: Tensor
    cbc: Tensor


def labels(env: ControlAffineEnv, pairs: PairSet, zeta: float) -> Labels:
    each = torch.stack([true_cbc(b, env.drift, env.gain, pairs.X, pairs.U) for b in env.barriers], dim=-1)
    cbc = each[:, 0] if each.shape[1] == 1 else each.min(dim=-1).values
    return Labels(env.is_safe(pairs.Xnext), cbc > zeta, cbc)


def evaluate(ctx: Context, model: Any, pairs: PairSet, truth: Labels) -> tuple[dict[str, float], Tensor]:
    """Verify every pair under the run's chance constraint; confusion (both labels, both normalisations) and
    calibration as flat metrics."""
    check = ctx.constraint.verify(model, ctx.env.barriers, pairs.X, pairs.U)
    var = check.var[:, 0] if check.var.shape[1] == 1 else check.var
    out: dict[str, float] = {"verify/failures": float(check.n_failed)}
    out["verify/cbc_std"] = float(var.clamp_min(0).sqrt().nanmean())  # posterior std of CBC on the pair set
    if len(ctx.env.barriers) > 1:  # which barrier decides the rejections
        binding = check.binding[~check.admit]
        for j, name in enumerate(ctx.env.barriers.names):
            out[f"verify/binding/{name}"] = float((binding == j).sum())
    for name, label in zip(LABELS, (truth.next_safe, truth.cbc_safe), strict=True):
        conf = Confusion.of(check.admit, label)
        out.update(namespaced(f"{name}/pct", conf.percent_of_all()))
        out.update(namespaced(f"{name}/ratio", conf.per_class()))
        out.update(namespaced(f"{name}/count", conf._asdict()))
    cal = Calibration.of(check.admit, truth.cbc, ctx.constraint)
    out.update(namespaced("calibration", {"admitted": cal.n_admitted, "violations": cal.n_violations}))
    out[CALIBRATION_RATE] = cal.rate
    out[CALIBRATION_ALLOWED] = cal.allowed
    return out, check.admit


GRID_POINTS = 625  # states of the model-error grid: 25 per axis at n = 2, 5 at n = 4, 2 at n = 6


def grid_error(ctx: Context, model: Any, params: dict[str, Any]) -> float:
    """RMSE of the posterior mean of vec F against the true F on a grid over the pair-set box, ⌊625^(1/n)⌋
    (at least 2) points per axis, so its size does not grow as 25ⁿ."""
    low, high = params["start_low"], params["start_high"]
    per_axis = max(2, int(round(GRID_POINTS ** (1.0 / len(low)), 9)))
    axes = [torch.linspace(lo, hi, per_axis, dtype=torch.float64) for lo, hi in zip(low, high, strict=True)]
    grid = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(axes))
    return model_error(model.posterior(grid).M, ctx.env.dynamics(grid))


def _log_pairs(tracker: Recorder, pairs: PairSet, truth: Labels, admit: Tensor | None = None) -> None:
    frame = pairs.frame()
    frame["next_safe"] = truth.next_safe.numpy()
    frame["cbc_true"] = truth.cbc.numpy()
    if admit is not None:
        frame["admit"] = admit.numpy()
    tracker.log_text(frame.to_csv(index=False), "pairs.csv")


ROW_STAGES = ("pair set and its labels", "GP fit", "verification", "figure")  # `table_row`'s progress bar
STAGE_BAR = "{desc}: {n_fmt}/{total_fmt} stages |{bar:10}| [{elapsed}] {postfix}"  # no ETA: unequal stages


def _next_stage(stages: Any, index: int | None) -> None:
    """Count a stage of `table_row` done and name the next (None: the last was done, close the bar)."""
    stages.update()
    if index is None:
        stages.close()
    else:
        stages.set_postfix_str(ROW_STAGES[index])


def table_row(ctx: Context, tracker: Recorder, **params: Any) -> dict[str, float]:
    """One row of Table 4.3/4.4 at the run's (p, ζ); its stages on a progress bar."""
    stages = tqdm(total=len(ROW_STAGES), desc=f"exp1 {type(ctx.env).__name__}", bar_format=STAGE_BAR)
    stages.set_postfix_str(ROW_STAGES[0])
    pairs = pair_set(ctx.env, params, ctx.streams.integer("pairs"))
    truth = labels(ctx.env, pairs, ctx.constraint.zeta)
    _next_stage(stages, 1)
    data = prior_data(ctx.env, params, ctx.streams.integer("seed_data"))
    model = ctx.model.fit(data.X, data.U, data.Xdot)  # one GP regression pass
    _next_stage(stages, 2)
    metrics, admit = evaluate(ctx, model, pairs, truth)
    metrics["model/rmse"] = grid_error(ctx, model, params)
    metrics.update(fit_metrics(model))
    metrics["data/n_init"] = float(len(data))
    metrics[UNSAFE_SHARE] = float((~truth.next_safe).double().mean())
    _log_pairs(tracker, pairs, truth, admit)
    oracle, _ = evaluate(ctx, OracleModel(ctx.env), pairs, truth)
    metrics.update({f"oracle/{k}": v for k, v in oracle.items() if k.startswith(("next/pct", "cbc/pct"))})
    _next_stage(stages, 3)
    tracker.log_metrics(metrics)  # before any figure is drawn
    title = f"{type(model).__name__}, p = {ctx.constraint.p:g}, ζ = {ctx.constraint.zeta:g}"
    tracker.log_figure(pair_figure(ctx.env, pairs, admit, truth.next_safe, title), "pairs.png")
    _next_stage(stages, None)
    return metrics


def plane(env: ControlAffineEnv, X: Tensor) -> tuple[int, int]:
    """The two state coordinates a pair figure shows: those the barriers depend on (their gradients at the pair
    states), completed by the next coordinate (a position's velocity) when the barriers use only one."""
    used = (
        (torch.stack([b.grad(X).abs().sum(0) for b in env.barriers]).sum(0) > 0).nonzero().flatten().tolist()
    )
    used = used or [0]
    return (used[0], used[1]) if len(used) >= 2 else (used[0], (used[0] + 1) % env.n)


def pair_figure(env: ControlAffineEnv, pairs: PairSet, admit: Tensor, safe: Tensor, title: str) -> Any:
    """The pair set in the plane of two state coordinates (`plane`; the others at their median over the pairs),
    coloured by outcome, with the unsafe region {some h_j < 0} shaded."""
    i, j = plane(env, pairs.X)
    X = pairs.X.numpy()
    pad = 0.05 * (X.max(0) - X.min(0))
    axes = [
        np.linspace(lo, hi, 200)
        for lo, hi in zip(X.min(0)[[i, j]] - pad[[i, j]], X.max(0)[[i, j]] + pad[[i, j]], strict=True)
    ]
    g1, g2 = np.meshgrid(*axes)
    states = np.tile(np.median(X, axis=0), (g1.size, 1))
    states[:, i], states[:, j] = g1.ravel(), g2.ravel()
    h = env.barriers.min_h(torch.as_tensor(states)).reshape(g1.shape).numpy()
    labels = (f"x{i + 1}", f"x{j + 1}")
    return plots.pair_outcomes(X[:, [i, j]], admit.numpy(), safe.numpy(), h, (g1, g2), title, labels)


def episodic(ctx: Context, tracker: Recorder, **params: Any) -> dict[str, float]:
    """Figure 4.6: per-episode verification of the fixed set while the GP learns from safe exploration."""
    pairs = pair_set(ctx.env, params, ctx.streams.integer("pairs"))
    truth = labels(ctx.env, pairs, ctx.constraint.zeta)
    data = prior_data(ctx.env, params, ctx.streams.integer("seed_data"))
    model = ctx.model.fit(data.X, data.U, data.Xdot)
    rng = ctx.streams.numpy("explore_start")

    def start() -> np.ndarray:
        return rng.uniform(params["explore_low"], params["explore_high"])

    settings = Exploration(ctx.horizon, params["on_infeasible"], params["patience"], restart=start)
    rows: list[dict[str, float]] = []
    stats, totals = None, dict.fromkeys(EXPLORE_TOTALS, 0)
    desc = f"{type(ctx.env).__name__} {type(ctx.explorer).__name__}"
    for episode in tqdm(range(ctx.episodes + 1), desc=desc, unit="evaluation"):
        metrics, admit = _evaluation(ctx, model, pairs, truth, params, len(data), stats)
        tracker.log_metrics(metrics, step=episode)
        rows.append({"episode": episode, **metrics})
        if episode == ctx.episodes:
            continue  # the last evaluation: the loop and its progress bar end here
        ctx.explorer.reset_stats()
        seed = ctx.streams.integer("explore_reset", episode)
        gathered, stats = explore_episode(
            ctx.env, model, ctx.explorer, ctx.constraint, settings, seed=seed, x0=start()
        )
        for key in totals:
            totals[key] += getattr(stats, key)
        data = data + gathered
        model = model.fit(data.X, data.U, data.Xdot)  # Algorithm 3, line 16
    _log_pairs(tracker, pairs, truth, admit)  # admit: the final model's verification
    return _episodic_summary(ctx, tracker, pairs, truth, rows, totals, len(data))


def _evaluation(
    ctx: Context,
    model: DynamicsModel,
    pairs: PairSet,
    truth: Labels,
    params: dict[str, Any],
    points: int,
    stats: EpisodeStats | None,
) -> tuple[dict[str, float], Tensor]:
    """One episode's metrics: the fixed set verified under the current model, the model's fit and data, and the
    last exploration episode's counters (none before the first)."""
    metrics, admit = evaluate(ctx, model, pairs, truth)
    metrics["model/rmse"] = grid_error(ctx, model, params)
    metrics.update(fit_metrics(model))
    metrics["data/points"] = float(points)
    if stats is not None:
        metrics.update(stats.metrics())
        metrics.update(namespaced("explorer", {k: float(v) for k, v in ctx.explorer.stats.items()}))
    return metrics, admit


def _episodic_summary(
    ctx: Context,
    tracker: Recorder,
    pairs: PairSet,
    truth: Labels,
    rows: list[dict[str, float]],
    totals: dict[str, int],
    points: int,
) -> dict[str, float]:
    """episodes.csv, the run's ``summary/*`` metrics (the exploration's totals and the final verification) and
    then figure 4.6 (with the oracle model's share of safe pairs admitted as its ceiling)."""
    frame = pd.DataFrame(rows)
    tracker.log_text(frame.to_csv(index=False), "episodes.csv")
    final = rows[-1]
    values = {
        DATA_POINTS: float(points),
        UNSAFE_VISITS: float(totals["unsafe_visits"]),
        REJECTION_RATE: totals["rejected"] / max(totals["attempts"], 1),
        QP_REPAIRS: float(totals["filtered"]),
        QP_FALLBACKS: float(totals["infeasible"]),
        RESTARTS: float(totals["restarts"]),
        FAILURES: float(totals["failed"]),
        MODEL_RMSE: final["model/rmse"],
        ADMIT_SAFE: final[ratio("next", ADMIT_SAFE)],
        ADMIT_UNSAFE: final[ratio("next", ADMIT_UNSAFE)],
        ADMIT_SAFE_ORACLE: final[ratio("cbc", ADMIT_SAFE)],
        ADMIT_UNSAFE_ORACLE: final[ratio("cbc", ADMIT_UNSAFE)],
        CALIBRATION: final[CALIBRATION_RATE],
    }
    summary = {f"summary/{name}": values[name] for name in SUMMARY}
    tracker.log_metrics(summary)  # before the figure: a figure that fails loses no number
    oracle, _ = evaluate(ctx, OracleModel(ctx.env), pairs, truth)
    knobs = f"p = {ctx.constraint.p:g}, ζ = {ctx.constraint.zeta:g}"
    title = f"{type(ctx.env).__name__}, {type(ctx.explorer).__name__}: {knobs}"
    figure = plots.confusion_curves(frame, title=title, reference=oracle[ratio("next", ADMIT_SAFE)])
    tracker.log_figure(figure, "fig4_6.png")
    return summary
