"""Build the objects of a run from its config, run the task under a tracker, and assemble sweeps.

Data flows one way: config -> built objects (`build`) -> task -> metrics -> tracker. A task is a function
``task(ctx: Context, tracker) -> dict[str, float]`` named by ``cfg.task._target_``; its config may name a
``check(params, ctx)`` function that validates the task's keys against the built objects before any run exists,
and an ``assemble`` function that turns the child runs of a multirun into the parent's tables. An env config's
``geometry`` node (the boxes its experiments act in) is read by the task configs, never passed to the constructor.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from typing import Any

import torch
from hydra.errors import InstantiationException
from hydra.utils import get_method, instantiate
from omegaconf import DictConfig, OmegaConf

from experiments.config import ConfigError, to_container, validate
from safelearn import tracking
from safelearn.agents import ActorCritic
from safelearn.envs.base import ControlAffineEnv
from safelearn.exploration.base import Explorer
from safelearn.models.base import DynamicsModel

_NOT_ARGS = ("name", "assemble", "objective", "check", "geometry")


@dataclass
class Context:
    """Everything a task needs, built from the config; tasks never read the config object itself."""

    env: ControlAffineEnv
    model: DynamicsModel
    explorer: Explorer
    optimizer: ActorCritic | None
    seed: int
    p: float
    zeta: float
    lam: float
    bound: str
    episodes: int
    horizon: int
    config: dict[str, Any]


def _args(node: Any) -> dict[str, Any]:
    data = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node)
    return {k: v for k, v in data.items() if k not in _NOT_ARGS}


def build_env(node: Any) -> ControlAffineEnv:
    return instantiate(_args(node), _convert_="all")


def build_model(node: Any, env: ControlAffineEnv) -> DynamicsModel:
    return instantiate(_args(node), _convert_="all")(env=env)


def build_optimizer(node: Any, env: ControlAffineEnv, seed: int) -> ActorCritic | None:
    """The policy optimiser of Experiments 2-3, or None (``optimizer=none``: exploration only)."""
    if node is None or "_target_" not in node:
        return None
    return instantiate(_args(node), _convert_="all")(env=env, seed=seed)


def build_explorer(node: Any, ctx: Context, model: DynamicsModel, seed: int) -> Explorer:
    factory = instantiate(_args(node), _convert_="all")
    return factory(
        env=ctx.env, model=model, p=ctx.p, zeta=ctx.zeta, bound=ctx.bound, seed=seed, optimizer=ctx.optimizer
    )


def _built(group: str, make: Any) -> Any:
    """Call ``make()``; a bad constructor argument becomes one `ConfigError` naming the group."""
    try:
        return make()
    except InstantiationException as error:
        cause = error.__cause__ if error.__cause__ is not None else error
        raise ConfigError(group, ..., str(cause).splitlines()[0]) from None
    except (ValueError, TypeError) as error:
        raise ConfigError(group, ..., str(error).splitlines()[0]) from None


def build(cfg: DictConfig) -> Context:
    """Validate, seed and build env -> model -> optimizer -> explorer, in dependency order."""
    validate(cfg)
    torch.manual_seed(cfg.seed)
    config = to_container(cfg)
    env = _built("env", lambda: build_env(cfg.env))
    model = _built("model", lambda: build_model(cfg.model, env))
    horizon = cfg.horizon or env.max_episode_steps
    ctx = Context(
        env=env,
        model=model,
        explorer=None,  # type: ignore[arg-type]
        optimizer=None,
        seed=cfg.seed,
        p=cfg.p,
        zeta=cfg.zeta,
        lam=cfg.lam,
        bound=cfg.bound,
        episodes=cfg.episodes,
        horizon=int(horizon),
        config=config,
    )
    ctx.optimizer = _built("optimizer", lambda: build_optimizer(cfg.optimizer, env, cfg.seed))
    ctx.explorer = _built("explorer", lambda: build_explorer(cfg.explorer, ctx, model, cfg.seed))
    check = cfg.task.get("check")
    if check:
        get_method(check)(_args(cfg.task), ctx)  # raises ConfigError naming the task key
    return ctx


def run_tags(cfg: DictConfig) -> dict[str, Any]:
    """Tags that identify a run's kind: seed, task, and the short names of its env, model and explorer."""
    short = {g: str(cfg[g]._target_).rsplit(".", 1)[-1] for g in ("env", "model", "explorer")}
    return {"seed": cfg.seed, "task": cfg.task.name, **short}


def make_tracker(cfg: DictConfig, parent_run_id: str | None = None) -> tracking.Tracker:
    uri = tracking.resolve_tracking_uri(cfg.tracking.uri, cfg.paths.mlflow_db)
    commit, dirty = tracking.git_commit()
    return tracking.Tracker(
        uri,
        cfg.tracking.experiment,
        run_name=cfg.tracking.run_name,
        artifact_root=cfg.paths.artifacts,
        parent_run_id=parent_run_id,
        tags={**run_tags(cfg), "git_commit": commit, "git_dirty": dirty},
    )


def run(cfg: DictConfig) -> float:
    """One job: build everything (errors here create no run), then run the task under a tracker.

    Returns:
        The task's objective metric (what a sweep would optimise), NaN if it has none.
    """
    try:
        ctx = build(cfg)
        task = _built("task", lambda: instantiate(_args(cfg.task)))
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    parent = os.environ.get(tracking.PARENT_ENV)
    with make_tracker(cfg, parent_run_id=parent) as tracker:
        tracker.log_params(ctx.config)
        tracker.log_text(OmegaConf.to_yaml(cfg, resolve=True), "config.yaml")
        metrics = task(ctx, tracker)  # the task logs its own metrics
    objective = cfg.task.get("objective")
    return float(metrics.get(objective, float("nan"))) if objective else float("nan")


def assemble(cfg: DictConfig, parent: tracking.Tracker) -> None:
    """After a multirun: hand the parent and its children to the task's ``assemble`` function, if any."""
    name = cfg.task.get("assemble")
    if not name:
        return
    children = tracking.child_runs(parent.uri, parent.run_id)
    get_method(name)(parent, children, to_container(cfg))
