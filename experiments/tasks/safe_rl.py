"""The Algorithm-3 outer loop that Experiments 2 and 3 share, and what they report.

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
trajectories, and the run's artifacts (episodes.csv, trajectories.csv, policy.pt, figures; an optimiser's
inner progress in search.csv).

``shield=qp_filter`` (beyond the thesis) builds the CBF-QP filter (3.17) of the current GP once: on the true
system the policy's actions pass through it, and in both experiments the final policy is evaluated twice, as
learned (``summary/eval_*``) and deployed behind the filter (``summary/shielded_eval_*``).
"""

from __future__ import annotations

import io
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from experiments.tasks import aggregate, checks, plots
from experiments.tasks.context import Context, Recorder, fit_metrics
from experiments.tasks.exp1 import SEED_DATA
from safelearn.agents import save_policy
from safelearn.agents.episodes import Evaluation, evaluate_policy
from safelearn.agents.sources import STARTS, DataSource, LearnedModel, TrueSystem
from safelearn.data import Transitions, seed_data
from safelearn.exploration.qp_filter import QPFilter
from safelearn.loop import ON_INFEASIBLE, Exploration, explore_episode
from safelearn.metrics import namespaced
from safelearn.models.oracle import OracleModel
from safelearn.models.rollout import MODES, rollout_error

SHIELDS = ("none", "qp_filter")
SOURCES = ("true_system", "model")


def check_common(params: dict[str, Any], ctx: Context) -> None:
    """The task keys Experiments 2 and 3 share, against the built objects."""
    env = ctx.env
    if ctx.optimizer is None:
        raise checks.ConfigError(
            "optimizer", "none", "this task optimises a policy: use optimizer=actor_critic"
        )
    checks.choice(params, "source", SOURCES)
    for key in ("n_init", "segment", "hold", "explore_horizon", "refit_every"):
        checks.integer(params, key)
    checks.integer(params, "patience", optional=True)
    checks.choice(params, "on_infeasible", ON_INFEASIBLE)
    checks.choice(params, "start_check", checks.START_CHECKS)
    checks.choice(params, "shield", SHIELDS)
    if params["shield_k_alpha"] is not None:
        try:
            env.barrier.with_gains(params["shield_k_alpha"])
        except (ValueError, TypeError) as error:
            raise checks.ConfigError("task.shield_k_alpha", params["shield_k_alpha"], str(error)) from None
    checks.integer(params, "trajectory_index", low=0)
    if params["success_return"] is not None:
        checks.number(params, "success_return", -float("inf"))
    if params["trajectory_index"] >= env.n:
        raise checks.ConfigError(
            "task.trajectory_index", params["trajectory_index"], f"must be < n = {env.n}"
        )
    grid = params["eval_grid"]
    if not (
        isinstance(grid, list) and len(grid) == env.n and all(isinstance(g, int) and g >= 1 for g in grid)
    ):
        raise checks.ConfigError("task.eval_grid", grid, f"must be a list of {env.n} integers >= 1")
    checks.safe_box(env, params, "init_low", "init_high")
    checks.safe_box(env, params, "explore_low", "explore_high")
    checks.invariant_box(env, params, "explore_low", "explore_high", "start_check")
    if params["source"] == "model":
        checks.integer(params, "error_steps")
        checks.integer(params, "model_horizon", optional=True)
        checks.choice(params, "rollout", MODES)
        checks.choice(params, "rollout_starts", STARTS)


@dataclass
class Session:
    """One run of Experiment 2 or 3 (module docstring): the GP and its data D_true (seed data, then what safe
    exploration gathers), the evaluation grid, the data source, the true-system step counters and the rows."""

    ctx: Context
    params: dict[str, Any]
    data: Transitions = field(init=False)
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

    def __post_init__(self) -> None:
        ctx, streams = self.ctx, self.ctx.streams
        prior = (self.params[k] for k in SEED_DATA)
        self.data = seed_data(ctx.env, *prior, streams.integer("seed_data"))  # the safely gathered prior data
        ctx.model.fit(self.data.X, self.data.U, self.data.Xdot)
        self.starts = ctx.env.start_grid(self.params["eval_grid"])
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

    @property
    def true_steps(self) -> int:
        """True-system steps used as data: the policy's own (model-free) and safe exploration's."""
        return self.source.steps + self.explore_steps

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
        """The current policy's mean action on the true system from the grid of starts (no learning)."""
        start_time = time.perf_counter()
        result = evaluate_policy(self.ctx.env, self.ctx.optimizer.policy, self.starts, self.ctx.horizon)
        self.eval_steps += int(result.steps.sum())
        self.last_eval = result
        out = result.metrics(target=self.params["success_return"])
        out["eval/min_state"] = _min_state(result, self.params["trajectory_index"])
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

    def log_episode(self, tracker: Any, episode: int, metrics: dict[str, float]) -> None:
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

    def log_search(self, tracker: Any, start: int) -> None:
        """Log the optimiser's inner progress rows from ``start`` on (MLflow step = the row's ``step``)."""
        for row in self.ctx.optimizer.history[start:]:
            tracker.log_metrics({k: v for k, v in row.items() if "/" in k}, step=int(row["step"]))

    def finish(self, tracker: Any, title: str) -> dict[str, float]:
        """Artifacts (episodes.csv, trajectories.csv, policy.pt, figures) and the run's summary metrics."""
        ctx, params = self.ctx, self.params
        frame = pd.DataFrame(self.rows)
        tracker.log_text(frame.to_csv(index=False), "episodes.csv")
        trajectories = trajectory_frame(self.last_eval, params["trajectory_index"], ctx.env.dt)
        tracker.log_text(trajectories.to_csv(index=False), "trajectories.csv")
        if ctx.optimizer.history:
            tracker.log_text(pd.DataFrame(ctx.optimizer.history).to_csv(index=False), "search.csv")
        buffer = io.BytesIO()
        lam = ctx.optimizer.lam
        metadata = {"seed": ctx.seed, "optimizer": type(ctx.optimizer).__name__, "lam": lam}
        save_policy(buffer, ctx.optimizer.policy, ctx.optimizer.policy.features, metadata)
        tracker.log_bytes(buffer.getvalue(), "policy.pt")
        geometry = ctx.config["env"].get("geometry", {}).get("trajectory", {})
        tracker.log_figure(
            plots.return_curves({"eval (mean action)": [frame]}, "eval/return", title), "returns.png"
        )
        tracker.log_figure(
            plots.trajectories(
                {f"seed {ctx.seed}": [trajectories]}, ctx.env, params["trajectory_index"], geometry, title
            ),
            "trajectory.png",
        )
        shielded = self._deployed(tracker) if self.shield is not None else {}  # counts its eval steps too
        final = self.rows[-1]
        summary = {
            "summary/eval_return": final["eval/return"],
            "summary/eval_worst_return": final["eval/worst_return"],
            "summary/eval_goal": final["eval/goal"],
            "summary/eval_success": final["eval/success"],
            "summary/eval_safe_success": final["eval/safe_success"],
            "summary/eval_min_h": final["eval/min_h"],
            "summary/eval_min_state": final["eval/min_state"],
            "summary/eval_unsafe_visits": final["eval/unsafe_visits"],
            "summary/eval_unsafe_starts": final["eval/unsafe_starts"],
            "summary/eval_starts": float(len(self.starts)),
            "summary/policy_unsafe_visits": float(self.source.unsafe_visits),
            "summary/explore_unsafe_visits": float(self.explore_unsafe),
            "summary/true_steps": float(self.true_steps),
            "summary/true_steps_to_success": self.first["success"],
            "summary/true_steps_to_safe_success": self.first["safe_success"],
            "summary/eval_steps": float(self.eval_steps),
            "summary/search_cpu": self.search_cpu,
            "summary/lam": math.nan if lam is None else lam,
        }
        summary |= self._oracle_check() | shielded
        tracker.log_metrics(summary)
        return summary

    def _oracle_check(self) -> dict[str, float]:
        """The chance constraint (3.7) under the oracle (true F, zero variance: c = ζ − CBC) along the final
        evaluation's executed pairs: how many steps break it (c ≥ 0) and the largest c."""
        roll, env = self.last_eval.rollout, self.ctx.env
        c = self.ctx.constraint.values(
            OracleModel(env), env.barrier, roll.states[:-1][roll.alive], roll.actions[roll.alive]
        )
        return {
            "summary/eval_oracle_violations": float((c >= 0).sum()),
            "summary/eval_oracle_max_c": float(c.max()) if c.numel() else math.nan,
        }

    def _deployed(self, tracker: Any) -> dict[str, float]:
        """The final policy deployed behind the CBF-QP filter: its summary metrics and shielded trajectories."""
        ctx = self.ctx
        shielded = evaluate_policy(ctx.env, ctx.optimizer.policy, self.starts, ctx.horizon, self.shield)
        self.eval_steps += int(shielded.steps.sum())
        tracker.log_text(
            trajectory_frame(shielded, self.params["trajectory_index"], ctx.env.dt).to_csv(index=False),
            "trajectories_shielded.csv",
        )
        m = shielded.metrics(target=self.params["success_return"])
        return {
            "summary/shielded_eval_return": m["eval/return"],
            "summary/shielded_eval_goal": m["eval/goal"],
            "summary/shielded_eval_success": m["eval/success"],
            "summary/shielded_eval_safe_success": m["eval/safe_success"],
            "summary/shielded_eval_unsafe_visits": m["eval/unsafe_visits"],
            "summary/shielded_eval_min_h": m["eval/min_h"],
            "summary/shield_repairs": m["eval/shield_repairs"],
            "summary/shield_fallbacks": m["eval/shield_fallbacks"],
        }


def train(ctx: Context, tracker: Any, **params: Any) -> dict[str, float]:
    """Algorithm 3 with the run's policy optimiser and data source (module docstring)."""
    session = Session(ctx, params)
    name = type(ctx.env).__name__
    session.log_episode(tracker, 0, session.evaluate() | fit_metrics(ctx.model))  # the initial policy
    kind = "model-free" if params["source"] == "true_system" else "model-based"
    for iteration in tqdm(
        range(1, ctx.episodes + 1), desc=f"{ctx.config['task']['name']} {name}", unit="iteration"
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
    return session.finish(tracker, title)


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
    barrier = env.barrier if gains is None else env.barrier.with_gains(gains)
    return QPFilter(ctx.model, barrier, env.action_low, env.action_high, ctx.constraint)


def trajectory_frame(result: Evaluation | None, index: int, dt: float) -> pd.DataFrame:
    """Long-format trajectories of an evaluation: start, step, time, state (the plotted coordinate), h."""
    if result is None:
        return pd.DataFrame(columns=["start", "step", "time", "state"])
    roll = result.rollout
    valid = torch.cat([torch.ones_like(roll.alive[:1]), roll.alive], 0)  # (T+1, b)
    rows = []
    for b in range(roll.states.shape[1]):
        T = int(valid[:, b].sum())
        for t in range(T):
            rows.append({"start": b, "step": t, "time": t * dt, "state": float(roll.states[t, b, index])})
    return pd.DataFrame(rows)


def assemble(parent: Recorder, children: list[Any], ctx: Context, name: str) -> pd.DataFrame:
    """The sweep's table (per optimiser, λ and any other swept knob) over seeds, and its return/trajectory
    figures. Success is counted as `Session` records it (``summary/eval_success``, ``…_safe_success``)."""
    keys = [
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
    frame = aggregate.runs_frame(children, keys)
    if frame.empty:
        return frame
    frame["optimizer"] = frame.pop("optimizer._target_").map(lambda t: str(t).rsplit(".", 1)[-1])
    frame["lam"] = frame["lam"].astype(float)
    by = ["optimizer", "lam"] + [k for k in keys[2:] if frame[k].nunique(dropna=False) > 1]
    target = ctx.config["task"].get("success_return")
    if target is None:  # success = the goal state, reached from every evaluation start
        reached = "seeds reaching the goal from every start"
    else:  # a system without a goal state (the pendulum) succeeds by every start's return
        reached = f"seeds reaching eval return ≥ {target:g} from every start"
    goal_rate = {"share of starts reaching the goal": "summary/eval_goal"} if target is None else {}
    metrics = {
        reached: "summary/eval_success",
        "seeds reaching it safely": "summary/eval_safe_success",
        **goal_rate,
        "eval return": "summary/eval_return",
        "worst start's return": "summary/eval_worst_return",
        "eval min state": "summary/eval_min_state",
        "eval unsafe visits": "summary/eval_unsafe_visits",
        "oracle c ≥ 0 steps in eval": "summary/eval_oracle_violations",
        "training unsafe visits": "summary/policy_unsafe_visits",
        "exploration unsafe visits": "summary/explore_unsafe_visits",
        "true steps": "summary/true_steps",
        "true steps to first success": "summary/true_steps_to_success",
        "true steps to first safe success": "summary/true_steps_to_safe_success",
        "final λ": "summary/lam",
    }
    if frame.get("summary/search_cpu", pd.Series([0.0])).fillna(0).gt(0).any():  # a policy search ran
        metrics["search CPU s"] = "summary/search_cpu"
    if "summary/shielded_eval_return" in frame.columns:  # task.shield: the final policy behind the filter
        frame["shielded_safe"] = (frame["summary/shielded_eval_unsafe_visits"] == 0).astype(float)
        metrics |= {
            "shielded: seeds without an unsafe state": "shielded_safe",
            "shielded eval return": "summary/shielded_eval_return",
            "shielded eval unsafe visits": "summary/shielded_eval_unsafe_visits",
            "shield repairs": "summary/shield_repairs",
            "shield fallbacks": "summary/shield_fallbacks",
        }
    table = aggregate.over_seeds(frame, by, metrics)
    counts = [reached, "seeds reaching it safely"] + [c for c in metrics if c.startswith("shielded: seeds")]
    for column in counts:
        table[column] = table[column] * table["n_seeds"]  # counts, not shares
        table[f"{column} sd"] = np.nan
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
        if "summary/shielded_eval_return" in child.data.metrics:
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


def _artifact_frame(parent: Any, child: Any, artifact: str) -> pd.DataFrame:
    return pd.read_csv(io.StringIO(parent.read_text(child.info.run_id, artifact)))
