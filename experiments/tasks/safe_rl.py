"""The Algorithm-3 outer loop that Experiments 2 and 3 share (`train`, its keys `SafeRLTask` / `ModelBasedTask`).

Per iteration n (thesis Algorithm 3/4, beyond the thesis with any policy optimiser):
(lines 2–5) the optimiser improves π on experience from the run's data source — the true system (Experiment 2,
    ``source: true_system``: every step counted as data) or the learned model (Experiment 3, ``source: model``:
    GP rollouts from the start distribution or branched from visited states) — under the chance constraint (3.7);
(lines 6–16) one safe-exploration episode on the true system with the configured explorer, then the GP refit
    on D_true (every ``refit_every`` iterations; conditioned on the new data in between);
then the policy's mean action is evaluated on the true system from an even grid of the start distribution
(`ControlAffineEnv.start_grid`), without learning; on the model source the model rollout from the same starts
is also compared with the true trajectory (``model/rollout_error``).

Success is `safelearn.agents.episodes.Evaluation.success` (from every grid start: the goal, or a return of at
least ``success_return``) and ``safe_success`` (and no unsafe state); the summary records the true-system steps
at the first evaluation of each, the final evaluation's chance constraint under the oracle along the executed
trajectories, and the run's artifacts (`experiments.tasks.safe_rl_summary`; the sweep tables are
`experiments.tasks.safe_rl_tables`).

``shield=qp_filter`` (beyond the thesis) builds the CBF-QP filter (3.17) of the current GP once: on the true
system the policy's actions pass through it, and in both experiments the final policy is evaluated twice, as
learned (``summary/eval_*``) and deployed behind the filter (``summary/shielded_eval_*``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from omegaconf import MISSING
from tqdm import tqdm

from experiments.errors import ConfigError
from experiments.tasks import checks
from experiments.tasks.context import Context, Recorder, fit_metrics
from experiments.tasks.exp1 import prior_data
from experiments.tasks.params import (
    OnInfeasible,
    RolloutMode,
    RolloutStarts,
    Shield,
    Source,
    StartCheck,
    TaskConfig,
)
from experiments.tasks.safe_rl_summary import Record, finish
from safelearn.agents.episodes import Evaluation, evaluate_policy
from safelearn.agents.sources import DataSource, LearnedModel, TrueSystem
from safelearn.data import Transitions
from safelearn.exploration.qp_filter import QPFilter
from safelearn.loop import Exploration, explore_episode
from safelearn.metrics import namespaced
from safelearn.models.rollout import rollout_error


@dataclass
class SafeRLTask(TaskConfig):
    """`train`'s keys (conf/task/exp2.yaml; the boxes and the grid come from the system's ``geometry``)."""

    source: Source = MISSING
    n_init: int = MISSING
    init_low: list[float] = MISSING
    init_high: list[float] = MISSING
    segment: int = MISSING
    hold: int = MISSING
    explore_low: list[float] = MISSING
    explore_high: list[float] = MISSING
    explore_horizon: int = MISSING
    refit_every: int = MISSING
    patience: int | None = MISSING
    on_infeasible: OnInfeasible = MISSING
    start_check: StartCheck = MISSING
    eval_grid: list[int] = MISSING
    eval_centre: bool = MISSING
    shield: Shield = MISSING
    shield_k_alpha: list[float] | None = MISSING
    trajectory_index: int = MISSING
    success_return: float | None = MISSING
    success_hold: int | None = MISSING


@dataclass
class ModelBasedTask(SafeRLTask):
    """`train`'s keys with the model as the source (conf/task/exp3.yaml): the model rollouts'."""

    model_horizon: int | None = MISSING
    rollout: RolloutMode = MISSING
    rollout_starts: RolloutStarts = MISSING
    error_steps: int = MISSING


def check_common(params: dict[str, Any], ctx: Context) -> None:
    """The task keys Experiments 2 and 3 share, against the built objects (the schema has checked the types)."""
    env = ctx.env
    if ctx.optimizer is None:
        raise ConfigError("optimizer", "none", "this task optimises a policy: use optimizer=actor_critic")
    for key in ("n_init", "segment", "hold", "explore_horizon", "refit_every"):
        checks.integer(params, key)
    checks.integer(params, "patience", optional=True)
    if params["shield_k_alpha"] is not None:
        try:
            env.barriers.with_gains(params["shield_k_alpha"])
        except ValueError as error:
            raise ConfigError("task.shield_k_alpha", params["shield_k_alpha"], str(error)) from None
    checks.integer(params, "trajectory_index", low=0)
    if params["success_return"] is not None:
        checks.number(params, "success_return", -float("inf"))
    checks.integer(params, "success_hold", optional=True)
    if params["success_hold"] is not None and params["success_hold"] > ctx.horizon:
        raise ConfigError(
            "task.success_hold", params["success_hold"], f"must be <= the horizon {ctx.horizon}"
        )
    if params["trajectory_index"] >= env.n:
        raise ConfigError("task.trajectory_index", params["trajectory_index"], f"must be < n = {env.n}")
    grid = params["eval_grid"]
    if not (len(grid) == env.n and all(g >= 1 for g in grid)):
        raise ConfigError("task.eval_grid", grid, f"must be a list of {env.n} integers >= 1")
    # an evaluation keeps (T+1, starts, n) states and (T, starts, m) actions and masks, float64
    per_start = (ctx.horizon + 1) * (env.n + env.m + 4) * 8
    checks.memory("task.eval_grid", grid, math.prod(grid) * per_start, "the evaluation rollouts of the grid")
    optimizer = ctx.optimizer
    if hasattr(optimizer, "popsize"):  # a population search rolls popsize x starts candidates out at once
        starts = optimizer.n_starts + (0 if optimizer.corners is None else len(optimizer.corners))
        batch = optimizer.popsize * starts * per_start * 3  # the rollouts and the chance constraint's forms
        checks.memory(
            "optimizer.popsize", optimizer.popsize, batch, "a generation's batch of search rollouts"
        )
    checks.safe_box(env, params, "init_low", "init_high")
    checks.safe_box(env, params, "explore_low", "explore_high")
    checks.invariant_box(env, params, "explore_low", "explore_high", "start_check")
    if params["source"] == Source.model:
        if "error_steps" not in params:
            raise ConfigError("task.source", "model", "needs the model rollouts' keys: use task=exp3")
        checks.integer(params, "error_steps")
        checks.integer(params, "model_horizon", optional=True)


@dataclass
class Session(Record):
    """One run of Experiment 2 or 3 (module docstring): its `Record`, and the GP's data D_true (seed data, then
    what safe exploration gathers)."""

    data: Transitions = field(init=False)
    # the policy's state (state_dict values) at the last evaluation
    _evaluated: list[torch.Tensor] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        ctx, streams = self.ctx, self.ctx.streams
        self.data = prior_data(ctx.env, self.params, streams.integer("seed_data"))  # safely gathered
        ctx.model.fit(self.data.X, self.data.U, self.data.Xdot)
        # the evaluation grid, and the start box's centre besides it where the system asks (geometry.evaluation.centre)
        self.starts = ctx.env.start_grid(self.params["eval_grid"], centre=self.params["eval_centre"])
        self.shield = shield_for(ctx, self.params)
        self.source = self._source()
        self._explore_rng = streams.numpy("explore_start")

    def _source(self) -> DataSource:
        ctx, params, streams = self.ctx, self.params, self.ctx.streams
        rng = streams.numpy("rollout_starts")
        if params["source"] == "true_system":
            return TrueSystem(
                ctx.env,
                ctx.model,
                ctx.horizon,
                rng,
                reset_seeds=lambda e: streams.integer("policy_reset", e),
                shield=self.shield,
            )
        return LearnedModel(
            ctx.env,
            ctx.model,
            params["model_horizon"] or ctx.horizon,
            rng,
            mode=params["rollout"],
            starts=params["rollout_starts"],
            generator=streams.torch("model_samples"),
            visited=lambda: self.data.X,
        )

    def explore_and_refit(self, episode: int) -> dict[str, float]:
        """Algorithm 3, lines 6–16: one safe-exploration episode on the true system, then the GP refit."""
        ctx, params = self.ctx, self.params

        def start() -> np.ndarray:
            return self._explore_rng.uniform(params["explore_low"], params["explore_high"])

        ctx.explorer.reset_stats()
        start_time = time.perf_counter()
        settings = Exploration(params["explore_horizon"], params["on_infeasible"], params["patience"], start)
        gathered, stats = explore_episode(
            ctx.env,
            ctx.model,
            ctx.explorer,
            ctx.constraint,
            settings,
            seed=ctx.streams.integer("explore_reset", episode),
            x0=start(),
        )
        self.explore_steps += stats.applied
        self.explore_unsafe += stats.unsafe_visits
        self.data = self.data + gathered
        fit_time = time.perf_counter()
        if episode % params["refit_every"] == 0:  # line 16: retrain the hyperparameters and condition
            ctx.model.fit(self.data.X, self.data.U, self.data.Xdot)
        else:  # condition on the new data at the current hyperparameters
            ctx.model.condition(self.data.X, self.data.U, self.data.Xdot)
        out = stats.metrics()
        out["time/explore"] = fit_time - start_time
        out["time/fit"] = time.perf_counter() - fit_time
        out |= namespaced("explorer", {k: float(v) for k, v in ctx.explorer.stats.items()})
        return out | fit_metrics(ctx.model)

    def evaluate(self) -> dict[str, float]:
        """The current policy's mean action on the true system from the grid of starts (no learning). A policy
        whose state (its state_dict: weights and buffers) has not changed since the last evaluation (the
        iterations between two CMA-ES searches) keeps that evaluation (``eval/reused`` = 1): the system and the
        starts are deterministic, so a rerun would repeat it step for step, and it spends no ``eval_steps``."""
        start_time = time.perf_counter()
        weights = [t.detach().clone() for t in self.ctx.optimizer.policy.state_dict().values()]
        reused = self.last_eval is not None and all(
            torch.equal(a, b) for a, b in zip(weights, self._evaluated, strict=True)
        )
        if not reused:
            result = evaluate_policy(
                self.ctx.env,
                self.ctx.optimizer.policy,
                self.starts,
                self.ctx.horizon,
                hold=self.params["success_hold"],
            )
            self.eval_steps += int(result.steps.sum())
            self.last_eval, self._evaluated = result, weights
        result = self.last_eval
        out = result.metrics(target=self.params["success_return"])
        out["eval/min_state"] = _min_state(result, self.params["trajectory_index"])
        out["eval/reused"] = float(reused)
        out["time/eval"] = time.perf_counter() - start_time
        if isinstance(self.source, LearnedModel):
            out["model/rollout_error"] = rollout_error(
                self.ctx.model,
                self.ctx.env,
                self.ctx.optimizer.policy.mean_action,
                self.starts,
                steps=self.params["error_steps"],
            )
        return out

    def log_episode(self, tracker: Recorder, episode: int, metrics: dict[str, float]) -> None:
        """Log one iteration's metrics (MLflow step = iteration) with the cumulative true-system steps; the first
        (safe) success is the first evaluation whose ``eval/success`` (``eval/safe_success``) holds."""
        metrics = dict(metrics)
        self.search_cpu += metrics.get("time/search_cpu", 0.0)
        metrics["true_steps/policy"] = float(self.source.steps)
        metrics["true_steps/explore"] = float(self.explore_steps)
        metrics["true_steps/eval"] = float(self.eval_steps)
        metrics["true_steps"] = float(self.true_steps)
        for kind in self.first:
            if math.isnan(self.first[kind]) and metrics[f"eval/{kind}"] > 0:
                self.first[kind] = metrics["true_steps"]
        tracker.log_metrics(metrics, step=episode)
        self.rows.append({"episode": episode, **metrics})

    def log_search(self, tracker: Recorder, start: int) -> None:
        """Log the optimiser's inner progress rows from ``start`` on (MLflow step = the row's ``step``)."""
        for row in self.ctx.optimizer.history[start:]:
            tracker.log_metrics({k: v for k, v in row.items() if "/" in k}, step=int(row["step"]))


# The outer bar counts iterations without an ETA: their cost varies (a CMA-ES search runs on iterations 1, 1 + w,
# ..., the first the longest), and a long search shows its own bar over its generations, with its own ETA.
ITERATION_BAR = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} iterations [{elapsed}, {rate_fmt}]"


def train(ctx: Context, tracker: Recorder, **params: Any) -> dict[str, float]:
    """Algorithm 3 with the run's policy optimiser and data source (module docstring)."""
    session = Session(ctx, params)
    name = type(ctx.env).__name__
    session.log_episode(tracker, 0, session.evaluate() | fit_metrics(ctx.model))  # the initial policy
    kind = "model-free" if params["source"] == "true_system" else "model-based"
    for iteration in tqdm(
        range(1, ctx.episodes + 1),
        desc=f"{ctx.config['task']['name']} {name}",
        unit="iteration",
        bar_format=ITERATION_BAR,
    ):
        logged = len(ctx.optimizer.history)
        metrics = ctx.optimizer.improve(session.source, ctx.constraint)  # lines 2-5
        session.log_search(tracker, logged)
        metrics |= session.explore_and_refit(iteration)  # lines 6-16
        metrics |= session.evaluate()
        session.log_episode(tracker, iteration, metrics)
    lam = "" if ctx.optimizer.lam is None else f"λ = {ctx.lam:g}, "
    knobs = f"p = {ctx.constraint.p:g}, ζ = {ctx.constraint.zeta:g}, seed {ctx.seed}"
    title = f"{name} ({kind}, {type(ctx.optimizer).__name__}), {lam}{knobs}"
    return finish(session, tracker, title)


def _min_state(result: Evaluation, index: int) -> float:
    """The lowest value of the plotted state coordinate over the evaluated trajectories."""
    states = result.rollout.states[..., index]  # (T+1, b)
    valid = torch.cat([torch.ones_like(result.rollout.alive[:1]), result.rollout.alive], 0)
    return float(torch.where(valid, states, torch.inf).min())


def shield_for(ctx: Context, params: dict[str, Any]) -> QPFilter | None:
    """The CBF-QP filter (3.17) of the current belief that the policy's actions pass through, or None (the
    thesis), with the system's ECBF gains or ``shield_k_alpha``. It reads ``ctx.model`` at every call, so it
    follows the GP's refits."""
    if params["shield"] == "none":
        return None
    env, gains = ctx.env, params["shield_k_alpha"]
    barriers = env.barriers if gains is None else env.barriers.with_gains(gains)
    return QPFilter(ctx.model, barriers, env.action_low, env.action_high, ctx.constraint)
