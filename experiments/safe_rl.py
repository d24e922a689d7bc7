"""What Experiments 2 and 3 share: the safe-exploration phase and GP refit of Algorithm 3 (lines 6–16), the
evaluation of the policy on the true system, the per-episode bookkeeping, the run's artifacts and the sweep's
assembled table and figures.

A `Session` holds one run's state: the GP and its data D_true (seed data, then what safe exploration gathers),
the fixed evaluation starts, the true-system step counters, and the per-episode rows. The task (exp2: model-free,
exp3: model-based) does its policy-optimisation phase and calls `explore_and_refit`, `evaluate` and `log_episode`.

``shield=qp_filter`` (beyond the thesis) builds the CBF-QP filter (3.17) of the current GP once: Experiment 2
passes the policy's training actions through it, and in both experiments the final policy is evaluated twice,
as learned (``summary/eval_*``) and deployed behind the filter (``summary/shielded_eval_*``, with its repairs
and fallbacks), so the table shows what the policy learned and what the shielded system does.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
import torch

from experiments import aggregate, checks
from experiments.exp1 import seed_data
from experiments.runner import Context, construct, fit_metrics
from safelearn import plots
from safelearn.agents import LagrangeMultiplier, save_policy
from safelearn.agents.episodes import Evaluation, evaluate_policy
from safelearn.exploration.qp_filter import QPFilter
from safelearn.loop import ON_INFEASIBLE, Transitions, explore_episode
from safelearn.metrics import namespaced

SHIELDS = ("none", "qp_filter")
MULTIPLIERS = ("fixed", "auto")


def check_common(params: dict[str, Any], ctx: Context) -> None:
    """The task keys Experiments 2 and 3 share, against the built objects."""
    env = ctx.env
    if ctx.optimizer is None:
        raise checks.ConfigError(
            "optimizer", "none", "this task optimises a policy: use optimizer=actor_critic"
        )
    for key in ("n_init", "segment", "hold", "explore_horizon", "eval_starts", "refit_every"):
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
    checks.choice(params, "multiplier", MULTIPLIERS)
    checks.number(params, "multiplier_lr")
    checks.number(params, "violation_budget", 0.0, 1.0)
    checks.integer(params, "trajectory_index", low=0)
    if params["success_return"] is not None:
        checks.number(params, "success_return", -float("inf"))
    if params["trajectory_index"] >= env.n:
        raise checks.ConfigError(
            "task.trajectory_index", params["trajectory_index"], f"must be < n = {env.n}"
        )
    checks.safe_box(env, params, "init_low", "init_high")
    checks.safe_box(env, params, "explore_low", "explore_high")
    checks.invariant_box(env, params, "explore_low", "explore_high", "start_check")


@dataclass
class Session:
    """One run of Experiment 2 or 3 (module docstring)."""

    ctx: Context
    params: dict[str, Any]
    data: Transitions = field(init=False)
    starts: torch.Tensor = field(init=False)
    multiplier: LagrangeMultiplier = field(init=False)
    rows: list[dict[str, float]] = field(default_factory=list)
    steps: dict[str, int] = field(default_factory=lambda: {"policy": 0, "explore": 0, "eval": 0})
    explore_unsafe: int = 0
    policy_unsafe: int = 0
    first_goal: float = float("nan")
    last_eval: Evaluation | None = None
    shield: QPFilter | None = field(init=False)

    def __post_init__(self) -> None:
        ctx = self.ctx
        self.data = seed_data(ctx.env, self.params, ctx.seed)  # the safely gathered prior data set
        ctx.model.fit(self.data.X, self.data.U, self.data.Xdot)
        self.starts = torch.stack(
            [
                torch.as_tensor(ctx.env.reset(seed=10_000 + 97 * ctx.seed + i)[0], dtype=torch.float64)
                for i in range(self.params["eval_starts"])
            ]
        )
        auto = self.params["multiplier"] == "auto"
        self.multiplier = LagrangeMultiplier(
            "auto" if auto else ctx.lam,
            lr=self.params["multiplier_lr"],
            budget=self.params["violation_budget"],
            init=ctx.lam,
        )
        self._rng = np.random.default_rng(ctx.seed + 2)
        self.shield = shield_for(ctx, self.params)

    @property
    def lam(self) -> float:
        return self.multiplier.value

    def explore_and_refit(self, episode: int) -> dict[str, float]:
        """Algorithm 3, lines 6–16: one safe-exploration episode on the true system, then the GP refit."""
        ctx, params = self.ctx, self.params

        def start() -> np.ndarray:
            return self._rng.uniform(params["explore_low"], params["explore_high"])

        ctx.explorer.reset_stats()
        start_time = time.perf_counter()
        gathered, stats = explore_episode(
            ctx.env,
            ctx.model,
            ctx.explorer,
            p=ctx.p,
            zeta=ctx.zeta,
            bound=ctx.bound,
            horizon=params["explore_horizon"],
            seed=ctx.seed + 1000 + episode,
            x0=start(),
            on_infeasible=params["on_infeasible"],
            patience=params["patience"],
            restart=start,
        )
        self.steps["explore"] += stats.applied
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
        out |= self.model_metrics()
        return out

    def model_metrics(self) -> dict[str, float]:
        return fit_metrics(self.ctx.model)

    def evaluate(self) -> dict[str, float]:
        """The current policy's mean action on the true system from the fixed starts (no learning)."""
        start_time = time.perf_counter()
        result = evaluate_policy(self.ctx.env, self.ctx.optimizer.actor, self.starts, self.ctx.horizon)
        self.steps["eval"] += int(result.steps.sum())
        self.last_eval = result
        index = self.params["trajectory_index"]
        states = result.rollout.states[..., index]  # (T+1, b)
        valid = torch.cat([torch.ones_like(result.rollout.alive[:1]), result.rollout.alive], 0)
        out = result.metrics()
        out["eval/min_state"] = float(torch.where(valid, states, torch.inf).min())
        out["time/eval"] = time.perf_counter() - start_time
        return out

    def log_episode(self, tracker: Any, episode: int, metrics: dict[str, float]) -> None:
        """Log one episode's metrics (MLflow step = episode) with the cumulative true-system steps."""
        metrics = dict(metrics)
        metrics |= {f"true_steps/{k}": float(v) for k, v in self.steps.items()}
        metrics["true_steps"] = float(self.steps["policy"] + self.steps["explore"])
        metrics["policy/lam"] = self.lam
        target = self.params["success_return"]
        success = metrics.get("eval/goal", 0.0) > 0 if target is None else metrics["eval/return"] >= target
        if (
            np.isnan(self.first_goal) and success
        ):  # the first evaluation that reaches the goal (or the return)
            self.first_goal = metrics["true_steps"]
        tracker.log_metrics(metrics, step=episode)
        self.rows.append({"episode": episode, **metrics})

    def finish(self, tracker: Any, title: str) -> dict[str, float]:
        """Artifacts (episodes.csv, trajectories.csv, policy.pt, figures) and the run's summary metrics."""
        ctx, params = self.ctx, self.params
        frame = pd.DataFrame(self.rows)
        tracker.log_text(frame.to_csv(index=False), "episodes.csv")
        trajectories = trajectory_frame(self.last_eval, params["trajectory_index"], ctx.env.dt)
        tracker.log_text(trajectories.to_csv(index=False), "trajectories.csv")
        buffer = io.BytesIO()
        save_policy(
            buffer, ctx.optimizer.actor, ctx.optimizer.actor.features, {"seed": ctx.seed, "lam": self.lam}
        )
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
            "summary/eval_goal": final["eval/goal"],
            "summary/eval_min_h": final["eval/min_h"],
            "summary/eval_min_state": final["eval/min_state"],
            "summary/eval_unsafe_visits": final["eval/unsafe_visits"],
            "summary/policy_unsafe_visits": float(self.policy_unsafe),
            "summary/explore_unsafe_visits": float(self.explore_unsafe),
            "summary/true_steps": final["true_steps"],
            "summary/true_steps_to_goal": self.first_goal,
            "summary/eval_steps": float(self.steps["eval"]),
            "summary/lam": self.lam,
        } | shielded
        tracker.log_metrics(summary)
        return summary

    def _deployed(self, tracker: Any) -> dict[str, float]:
        """The final policy deployed behind the CBF-QP filter: its summary metrics and shielded trajectories."""
        ctx = self.ctx
        shielded = evaluate_policy(ctx.env, ctx.optimizer.actor, self.starts, ctx.horizon, self.shield)
        self.steps["eval"] += int(shielded.steps.sum())
        tracker.log_text(
            trajectory_frame(shielded, self.params["trajectory_index"], ctx.env.dt).to_csv(index=False),
            "trajectories_shielded.csv",
        )
        m = shielded.metrics()
        return {
            "summary/shielded_eval_return": m["eval/return"],
            "summary/shielded_eval_goal": m["eval/goal"],
            "summary/shielded_eval_unsafe_visits": m["eval/unsafe_visits"],
            "summary/shielded_eval_min_h": m["eval/min_h"],
            "summary/shield_repairs": m["eval/shield_repairs"],
            "summary/shield_fallbacks": m["eval/shield_fallbacks"],
        }


def shield_for(ctx: Context, params: dict[str, Any]) -> QPFilter | None:
    """The CBF-QP filter (3.17) of the current belief that the policy's actions pass through, or None (the
    thesis), with the system's ECBF gains or ``shield_k_alpha``. It reads ``ctx.model`` at every call, so it
    follows the GP's refits."""
    if params["shield"] == "none":
        return None
    env, gains = ctx.env, params["shield_k_alpha"]
    barrier = env.barrier if gains is None else env.barrier.with_gains(gains)
    return QPFilter(
        ctx.model, barrier, env.action_low, env.action_high, p=ctx.p, zeta=ctx.zeta, bound=ctx.bound
    )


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


def assemble(parent: Any, children: list[Any], config: dict[str, Any], name: str) -> pd.DataFrame:
    """The sweep's table (per λ, and per any other swept knob) over seeds, and its return/trajectory figures."""
    keys = [
        "lam",
        "optimizer.penalty",
        "optimizer.actor_lr",
        "task.shield",
        "task.multiplier",
        "env._target_",
    ]
    frame = aggregate.runs_frame(children, keys)
    if frame.empty:
        return frame
    frame["lam"] = frame["lam"].astype(float)
    by = ["lam"] + [k for k in keys[1:] if frame[k].nunique() > 1]
    target = config["task"].get("success_return")
    if target is None:  # success = the goal state, reached from every evaluation start
        reached, success = "seeds reaching the goal from every start", frame["summary/eval_goal"] >= 1.0
    else:  # a system without a goal state (the pendulum) succeeds by its return, as in log_episode
        reached, success = f"seeds reaching eval return ≥ {target:g}", frame["summary/eval_return"] >= target
    frame["success"] = success.astype(float)
    frame["safe_success"] = (success & (frame["summary/eval_unsafe_visits"] == 0)).astype(float)
    goal_rate = {"goal rate": "summary/eval_goal"} if target is None else {}  # no goal state: always 0
    metrics = {
        reached: "success",
        "seeds reaching it safely": "safe_success",
        **goal_rate,
        "eval return": "summary/eval_return",
        "eval min state": "summary/eval_min_state",
        "eval unsafe visits": "summary/eval_unsafe_visits",
        "training unsafe visits": "summary/policy_unsafe_visits",
        "exploration unsafe visits": "summary/explore_unsafe_visits",
        "true steps": "summary/true_steps",
        "true steps to first goal": "summary/true_steps_to_goal",
        "final λ": "summary/lam",
    }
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
    _sweep_figures(parent, children, config, by, name)
    return table


def _group_label(params: dict[str, str], by: list[str]) -> str:
    return ", ".join(
        f"{'λ' if k == 'lam' else k.split('.')[-1]} = {params.get(k)}" for k in by if k in params
    )


def _sweep_figures(
    parent: Any, children: list[Any], config: dict[str, Any], by: list[str], name: str
) -> None:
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
    env = construct("env", config["env"])
    geometry = config["env"].get("geometry", {}).get("trajectory", {})
    index = int(config["task"]["trajectory_index"])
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
