"""One baseline run: an SB3 algorithm on one system, one variant, one seed, tracked as one MLflow run.

The training environments are the system's gymnasium env inside `SafetyCost` (the unsafe-visit counter and, for
the "penalty" variant, the penalty), vectorised as rl-zoo does (``n_envs``, VecNormalize for ``normalize``).
Every ``eval_every`` training steps an `EvalCallback` runs the deterministic policy from the start grid
(`GridEvaluator`); the steps consumed by then are the training steps (``model.num_timesteps``); evaluation steps
are measurements and count as nothing. SB3 is seeded with the run's seed (its torch, numpy and random generators,
the action space and the environments), so the same config and seed give the same numbers on one machine.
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

import pandas as pd
import torch
from omegaconf import DictConfig, OmegaConf
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize
from tqdm import tqdm

from experiments.app import tracking
from experiments.baselines.config import SystemSpec
from experiments.baselines.evaluate import (
    Evaluation,
    GridEvaluator,
    Policy,
    first_safe_success,
    first_success,
)
from experiments.baselines.wrappers import SafetyCost, SafetyCounts

ROOT = Path(__file__).resolve().parents[2]
ALGORITHM_CLASSES: dict[str, type[BaseAlgorithm]] = {"sac": SAC, "ppo": PPO}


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


def build(cfg: DictConfig, spec: SystemSpec, job: Job, counts: SafetyCounts) -> tuple[BaseAlgorithm, VecEnv]:
    """The SB3 model on its vectorised, cost-wrapped training environments (rl-zoo's hyperparameters)."""
    hyper = cfg.algorithm[job.algorithm][job.system]
    kwargs: dict[str, Any] = OmegaConf.to_container(hyper.kwargs, resolve=True)  # type: ignore[assignment]
    barrier = spec.reference().barrier
    weight = spec.penalty if job.variant == "penalty" else 0.0
    factory = spec.env_factory()
    venv: VecEnv = DummyVecEnv(
        [lambda: SafetyCost(factory(), barrier, weight, counts) for _ in range(int(hyper.n_envs))]
    )
    if hyper.normalize:
        venv = VecNormalize(venv, gamma=kwargs.get("gamma", 0.99))
    cls = ALGORITHM_CLASSES[job.algorithm]
    return cls("MlpPolicy", venv, seed=job.seed, device="cpu", verbose=0, **kwargs), venv


def policy_of(model: BaseAlgorithm, venv: VecEnv) -> Policy:
    """The deterministic (mean) action on raw observations (normalised first when the env normalises them)."""

    def act(obs: Any) -> Any:
        if isinstance(venv, VecNormalize):
            obs = venv.normalize_obs(obs)
        return model.predict(obs, deterministic=True)[0]

    return act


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
        self.evaluations: list[Evaluation] = []
        self._next = every

    def _on_step(self) -> bool:
        self.bar.update(self.num_timesteps - self.bar.n)
        if self.num_timesteps >= self._next:
            self.run()
            self._next += self.every
        return True

    def run(self) -> Evaluation:
        """Evaluate now (the policy's current mean action) and log it at the current training step."""
        result = self.evaluate(policy_of(self.model, self.model.get_env()))
        evaluation = Evaluation(int(self.model.num_timesteps), result)
        self.evaluations.append(evaluation)
        train = {"train/unsafe_visits": self.counts.unsafe, "train/penalty": self.counts.penalty}
        self.tracker.log_metrics(result.metrics() | train, step=evaluation.steps)
        self.bar.set_postfix(
            ret=f"{result.returns.mean():.1f}", ok=int(result.succeeded.sum()), refresh=False
        )
        return evaluation


def history(evaluations: list[Evaluation]) -> pd.DataFrame:
    """One row per evaluation: training steps and the ``eval/*`` metrics."""
    return pd.DataFrame([{"steps": e.steps, **e.result.metrics()} for e in evaluations])


def run_job(cfg: DictConfig, job: Job, uri: str, parent: str | None, slot: int = 0) -> dict[str, Any]:
    """Train, evaluate and track one run; returns its row of ``baselines.csv`` and its evaluation history."""
    torch.set_num_threads(1)
    spec = SystemSpec.from_config(cfg, job.system)
    budget = int(cfg.system[job.system].budget[job.algorithm])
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
        model, venv = build(cfg, spec, job, counts)
        reference = spec.reference()
        evaluate = GridEvaluator(
            spec.env_factory(),
            spec.starts(),
            int(reference.max_episode_steps),
            reference.barrier,
            goal=reference.goal if spec.success_return is None else None,
            success_return=spec.success_return,
        )
        show = bool(cfg.progress) and "PYTEST_CURRENT_TEST" not in os.environ
        with tqdm(
            total=budget, desc=job.name, position=slot, leave=False, disable=not show, mininterval=5
        ) as bar:
            callback = EvalCallback(evaluate, spec.eval_every, counts, tracker, bar)
            model.learn(total_timesteps=budget, callback=callback)
        if not callback.evaluations or callback.evaluations[-1].steps != model.num_timesteps:
            callback.run()  # the final evaluation, at the end of training
        summary = summarise(callback.evaluations, counts, time.perf_counter() - start)
        tracker.log_metrics(summary, step=int(model.num_timesteps))
        tracker.log_text(history(callback.evaluations).to_csv(index=False), "evaluations.csv")
        if cfg.save_policy:
            save_policy(model, venv, tracker)
    row = {**job.__dict__, "budget": budget, "penalty_weight": config["penalty_weight"]}
    row |= {k.removeprefix("summary/"): v for k, v in summary.items()}
    row |= {"grid_starts": len(evaluate.starts), "run_id": tracker.run_id, "git_commit": commit[:10]}
    print(outcome_line(job, tracker.run_id, uri, cfg.tracking.experiment, row), file=sys.stdout, flush=True)
    return {"row": row, "history": history(callback.evaluations).assign(**job.__dict__)}


def run_config(cfg: DictConfig, job: Job) -> dict[str, Any]:
    """What one run computes, logged as its params: the job, the system's and the algorithm's config."""
    system = OmegaConf.to_container(cfg.system[job.system], resolve=True)
    penalty = float(system["penalty"]) if job.variant == "penalty" else 0.0  # type: ignore[index]
    return {
        **job.__dict__,
        "penalty_weight": penalty,
        "system_config": system,
        "algorithm_config": OmegaConf.to_container(cfg.algorithm[job.algorithm][job.system], resolve=True),
    }


def summarise(evaluations: list[Evaluation], counts: SafetyCounts, wall: float) -> dict[str, float]:
    """The ``summary/*`` metrics: the first (safe) success, the training counters, the final evaluation."""
    final = evaluations[-1].result
    return {
        "summary/steps_to_first_safe_success": first_safe_success(evaluations),
        "summary/steps_to_first_success": first_success(evaluations),
        "summary/train_steps": float(evaluations[-1].steps),
        "summary/train_unsafe_visits": float(counts.unsafe),
        "summary/train_penalty": float(counts.penalty),
        "summary/final_successes": float(final.succeeded.sum()),
        "summary/final_success": float(final.success),
        "summary/final_safe_success": float(final.safe_success),
        "summary/final_return": float(final.returns.mean()),
        "summary/final_unsafe_states": float(final.unsafe.sum()),
        "summary/final_min_h": float(final.min_h.min()),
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
    out.write(f"unsafe states {row['final_unsafe_states']:.0f} | store {uri}, experiment {experiment}")
    return out.getvalue()
