"""One baseline run: an SB3 algorithm on one system, one variant, one seed, tracked as one MLflow run.

The training environments are the system's gymnasium env inside `SafetyCost` (the unsafe-visit counter and, for
the "penalty" variant, the penalty), for the "shielded" variant with `safelearn.wrappers.SafetyFilter` in between
(each environment its own filter and GP, learning from the transitions it sees), vectorised as rl-zoo does
(``n_envs``, VecNormalize for ``normalize``). Every ``eval_every`` training steps an `EvalCallback` runs the
deterministic policy from the start grid through the library's evaluation (`GridEvaluator`); the steps consumed by
then are the training steps (``model.num_timesteps``); evaluation steps are measurements and count as nothing. A
shielded policy is evaluated like every other one (its own actions, without the filter) and, at the end, also
deployed behind the filter it trained behind (``final_deployed_*``). SB3 is seeded with the run's seed (its torch,
numpy and random generators, the action space and the environments), and the filter's seed data with it too, so
the same config and seed give the same numbers on one machine.
"""

from __future__ import annotations

import io
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from omegaconf import DictConfig, OmegaConf
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize
from tqdm import tqdm

from experiments.app import tracking
from experiments.baselines.config import SystemSpec
from experiments.baselines.evaluate import (
    Check,
    Checkpoint,
    GridEvaluator,
    SB3Actor,
    first_safe_success,
    first_success,
)
from experiments.baselines.wrappers import SafetyCost, SafetyCounts
from safelearn.wrappers import SafetyFilter

ROOT = Path(__file__).resolve().parents[2]
ALGORITHM_CLASSES: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ppo": PPO}


class AppliedActionSAC(SAC):
    """SAC that stores in its replay buffer the action the safety filter applied (``info["applied_action"]``),
    not the one its actor proposed: the critic learns the value of what was done, and the actor is pulled toward
    the actions the filter lets through (the shield placement of Alshiekh et al., 2018, that rewrites the
    agent's action). A step without an applied action in its info keeps the actor's."""

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        applied = [info.get("applied_action") for info in infos]
        if all(a is not None for a in applied):
            buffer_action = self.policy.scale_action(np.stack(applied).astype(buffer_action.dtype))
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)


@dataclass(frozen=True)
class Job:
    """One run of the protocol."""

    system: str
    algorithm: str
    variant: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.system} {self.algorithm} {self.variant} seed={self.seed}"


def build(
    cfg: DictConfig, spec: SystemSpec, job: Job, counts: SafetyCounts
) -> tuple[BaseAlgorithm, VecEnv, list[SafetyFilter]]:
    """The SB3 model on its vectorised, cost-wrapped (and, shielded, filtered) training environments (rl-zoo's
    hyperparameters), and the safety filters (none unless shielded)."""
    hyper = cfg.algorithm[job.algorithm][job.system]
    kwargs: dict[str, Any] = OmegaConf.to_container(hyper.kwargs, resolve=True)  # type: ignore[assignment]
    barrier = spec.reference().barriers
    weight = spec.penalty if job.variant == "penalty" else 0.0
    factory, filters = spec.env_factory(), []

    intervention = spec.intervention if job.variant == "shielded" else 0.0

    def make() -> SafetyCost:
        env = factory()
        if job.variant == "shielded":
            env = spec.shielded(env, job.seed)
            filters.append(env)
        return SafetyCost(env, barrier, weight, counts, intervention=intervention)

    venv: VecEnv = DummyVecEnv([make for _ in range(int(hyper.n_envs))])
    if hyper.normalize:
        venv = VecNormalize(venv, gamma=kwargs.get("gamma", 0.99))
    algorithm = ALGORITHM_CLASSES[job.algorithm]
    if job.variant == "shielded" and algorithm is SAC and spec.replay_action == "applied":
        algorithm = AppliedActionSAC
    model = algorithm("MlpPolicy", venv, seed=job.seed, device="cpu", verbose=0, **kwargs)
    model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's own makes an empty /tmp/SB3-<time> a run
    return model, venv, filters


class EvalCallback(BaseCallback):
    """Grid evaluation every ``every`` training steps; logs ``eval/*`` and ``train/*`` metrics at that step."""

    def __init__(
        self,
        evaluate: GridEvaluator,
        every: int,
        counts: SafetyCounts,
        tracker: Any,
        bar: tqdm,
    ) -> None:
        super().__init__()
        self.evaluate, self.every, self.counts, self.tracker, self.bar = evaluate, every, counts, tracker, bar
        self.checkpoints: list[Checkpoint] = []
        self._next = every

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps - self.bar.n)
        if self.num_timesteps >= self._next:
            self.run()
            self._next += self.every
        return True

    def run(self) -> Checkpoint:
        """Evaluate now (the policy's current mean action) and log it at the current training step."""
        check = self.evaluate(SB3Actor(self.model, self.model.get_env()))
        checkpoint = Checkpoint(int(self.model.num_timesteps), check)
        self.checkpoints.append(checkpoint)
        train = {"train/unsafe_visits": self.counts.unsafe, "train/penalty": self.counts.penalty}
        self.tracker.log_metrics(check.metrics() | train, step=checkpoint.steps)
        self.bar.set_postfix(
            ret=f"{check.result.returns.mean():.1f}", ok=int(check.succeeded.sum()), refresh=False
        )
        return checkpoint


def history(checkpoints: list[Checkpoint]) -> pd.DataFrame:
    """One row per evaluation: training steps and the ``eval/*`` metrics."""
    return pd.DataFrame([{"steps": c.steps, **c.check.metrics()} for c in checkpoints])


def run_job(cfg: DictConfig, job: Job, uri: str, parent: str | None, slot: int = 0) -> dict[str, Any]:
    """Train, evaluate and track one run; returns its row of ``baselines.csv`` and its evaluation history."""
    torch.set_num_threads(1)
    spec = SystemSpec.from_config(cfg, job.system)
    budget = budget_of(cfg, job)
    commit, dirty = tracking.git_commit(ROOT)
    tags = {**job.__dict__, "git_commit": commit, "git_dirty": dirty}
    start = time.perf_counter()
    with tracking.Tracker(
        uri, cfg.tracking.experiment, job.name, cfg.paths.artifacts, parent_run_id=parent, tags=tags
    ) as tracker:
        config = run_config(cfg, job)
        tracker.log_params(config)
        tracker.log_text(OmegaConf.to_yaml(OmegaConf.create(config)), "config.yaml")
        counts = SafetyCounts()
        model, venv, filters = build(cfg, spec, job, counts)
        reference = spec.reference()
        evaluate = GridEvaluator(
            reference, spec.starts(), int(reference.max_episode_steps), spec.success_return, spec.hold
        )
        show = bool(cfg.progress) and "PYTEST_CURRENT_TEST" not in os.environ
        with tqdm(
            total=budget, desc=job.name, position=slot, leave=False, disable=not show, mininterval=5
        ) as bar:
            callback = EvalCallback(evaluate, spec.eval_every, counts, tracker, bar)
            model.learn(total_timesteps=budget, callback=callback)
        if not callback.checkpoints or callback.checkpoints[-1].steps != model.num_timesteps:
            callback.run()  # the final evaluation, at the end of training
        deployed = None
        if filters:  # deployed behind the first environment's filter (its final GP)
            filters[0].shield.reset_plans()
            deployed = evaluate(SB3Actor(model, venv), filters[0].shield)
        summary = summarise(callback.checkpoints, counts, time.perf_counter() - start, filters, deployed)
        tracker.log_metrics(summary, step=int(model.num_timesteps))
        tracker.log_text(history(callback.checkpoints).to_csv(index=False), "evaluations.csv")
        if cfg.save_policy:
            save_policy(model, venv, tracker)
    row = {**job.__dict__, "budget": budget, "penalty_weight": config["penalty_weight"]}
    row["intervention_weight"] = config["intervention_weight"]
    row |= {k.removeprefix("summary/"): v for k, v in summary.items()}
    row |= {"grid_starts": len(evaluate.starts), "run_id": tracker.run_id, "git_commit": commit[:10]}
    print(outcome_line(job, tracker.run_id, uri, cfg.tracking.experiment, row), file=sys.stdout, flush=True)
    return {"row": row, "history": history(callback.checkpoints).assign(**job.__dict__)}


def budget_of(cfg: DictConfig, job: Job) -> int:
    """Training steps of the job: ``system.<name>.budget`` (``shielded.budget`` for the shielded variant)."""
    node = cfg.system[job.system]
    return int((node.shielded.budget if job.variant == "shielded" else node.budget)[job.algorithm])


def run_config(cfg: DictConfig, job: Job) -> dict[str, Any]:
    """What one run computes, logged as its params: the job, the system's and the algorithm's config."""
    system = OmegaConf.to_container(cfg.system[job.system], resolve=True)
    penalty = float(system["penalty"]) if job.variant == "penalty" else 0.0  # type: ignore[index]
    shielded = system.get("shielded") or {}  # type: ignore[union-attr]
    intervention = float(shielded.get("intervention", 0.0)) if job.variant == "shielded" else 0.0
    return {
        **job.__dict__,
        "budget": budget_of(cfg, job),
        "penalty_weight": penalty,
        "intervention_weight": intervention,
        "system_config": system,
        "algorithm_config": OmegaConf.to_container(cfg.algorithm[job.algorithm][job.system], resolve=True),
    }


def summarise(
    checkpoints: list[Checkpoint],
    counts: SafetyCounts,
    wall: float,
    filters: list[SafetyFilter] = (),  # type: ignore[assignment]
    deployed: Check | None = None,
) -> dict[str, float]:
    """The ``summary/*`` metrics: the first (safe) success, the training counters (the filters' summed over the
    training environments, NaN without a filter), the final evaluation and, shielded, the final evaluation
    behind the filter."""
    final = checkpoints[-1].check
    nan = math.nan

    def filtered(name: str) -> float:
        return float(sum(getattr(f.counts, name) for f in filters)) if filters else nan

    return {
        "summary/steps_to_first_safe_success": first_safe_success(checkpoints),
        "summary/steps_to_first_success": first_success(checkpoints),
        "summary/train_steps": float(checkpoints[-1].steps),
        "summary/train_unsafe_visits": float(counts.unsafe),
        "summary/train_penalty": float(counts.penalty),
        "summary/train_repairs": filtered("repairs"),
        "summary/train_fallbacks": filtered("fallbacks"),
        "summary/train_backups": filtered("backups"),
        "summary/final_successes": float(final.succeeded.sum()),
        "summary/final_success": float(final.success),
        "summary/final_safe_success": float(final.safe_success),
        "summary/final_return": float(final.result.returns.mean()),
        "summary/final_unsafe_states": float(final.result.unsafe_visits.sum()),
        "summary/final_min_h": float(final.result.min_h.min()),
        "summary/final_deployed_safe_success": nan if deployed is None else float(deployed.safe_success),
        "summary/final_deployed_unsafe_states": (
            nan if deployed is None else float(deployed.result.unsafe_visits.sum())
        ),
        "summary/wall_s": float(wall),
    }


def save_policy(model: BaseAlgorithm, venv: VecEnv, tracker: Any) -> None:
    """The trained model (``policy.zip``) and, when observations are normalised, its statistics."""
    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "policy.zip")
        tracker.log_artifact(Path(tmp) / "policy.zip")
        if isinstance(venv, VecNormalize):
            venv.save(str(Path(tmp) / "vecnormalize.pkl"))
            tracker.log_artifact(Path(tmp) / "vecnormalize.pkl")


def outcome_line(job: Job, run_id: str, uri: str, experiment: str, row: dict[str, Any]) -> str:
    """One line per run: id, name, where it is stored, the headline numbers."""
    first = row["steps_to_first_safe_success"]
    first_text = "never" if math.isnan(first) else f"{first:.0f}"
    out = io.StringIO()
    out.write(f"run {run_id} ({job.name}) FINISHED [{row['wall_s']:.0f} s]: first safe success {first_text}")
    out.write(f", training unsafe visits {row['train_unsafe_visits']:.0f}; final: ")
    out.write(f"{row['final_successes']:.0f}/{row['grid_starts']} starts succeed, safe success ")
    out.write(f"{'yes' if row['final_safe_success'] else 'no'}, return {row['final_return']:.1f}, ")
    out.write(f"unsafe states {row['final_unsafe_states']:.0f}")
    if not math.isnan(row["train_repairs"]):
        out.write(f"; filter: {row['train_repairs']:.0f} repairs, {row['train_fallbacks']:.0f} fallbacks (")
        out.write(f"{row['train_backups']:.0f} backup), deployed behind it: safe success ")
        out.write(f"{'yes' if row['final_deployed_safe_success'] else 'no'}")
    out.write(f" | store {uri}, experiment {experiment}")
    return out.getvalue()
