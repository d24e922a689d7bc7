"""Build the objects of a run from its config, run the task under a tracker, and assemble sweeps.

Data flows one way: config -> built objects (`build`) -> task -> metrics -> tracker. A task is a function
``task(ctx: Context, tracker) -> dict[str, float]`` named by ``cfg.task._target_``; its config may name a
``check(params, ctx)`` function that validates the task's keys against the built objects before any run exists,
and an ``assemble`` function that turns the child runs of a multirun into the parent's tables. An env config's
``geometry`` node (the boxes its experiments act in) is read by the task configs, never passed to the constructor.

A key the constructor does not take, an argument it refuses (`safelearn.errors.ArgumentError`), or a
TypeError/ValueError it raises while a value is not of its parameter's annotated type (``env.damping=abc``) is one
`ConfigError` line; anything else is a traceback (`construct`). Every run is
tagged ``config_key``: a digest of its resolved config without ``tracking``/``paths`` and of the code version
(commit + uncommitted changes). A job of a multirun whose key already has a FINISHED run (``tracking.resume``,
default true) does not recompute: its child run copies that run's metrics and artifacts (tag ``resumed_from``),
so a rerun of a killed sweep redoes only the unfinished jobs and the parent's table sees every job. At the end
of every run one line on stdout names the run, its headline metrics and the store.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import os
import sys
import time
from collections.abc import Collection
from pathlib import Path
from typing import Any

import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.utils import get_method, instantiate
from omegaconf import DictConfig, OmegaConf

from experiments.app import numerics, signals, store, tracking, warning_lines
from experiments.app.config import describe_overrides, to_container
from experiments.app.validation import describe, fits, validate
from experiments.errors import ConfigError
from experiments.tasks.context import Context
from safelearn.chance import ChanceConstraint
from safelearn.errors import ArgumentError
from safelearn.seeding import Streams

ROOT = Path(__file__).resolve().parents[2]
SWEPT_ENV = "SAFELEARN_SWEPT"  # the swept keys of a multirun, set by the launching process (names the jobs)
_NOT_ARGS = ("name", "assemble", "objective", "check", "geometry")
_NOISE = ("tracking", "paths")  # where a run is stored, not what it computes


def _args(node: Any) -> dict[str, Any]:
    data = OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else dict(node)
    return {k: v for k, v in data.items() if k not in _NOT_ARGS}


def _resolve(key: str, path: str) -> Any:
    """The callable a ``_target_`` names, located by Hydra's own rules (its partial, never called)."""
    try:
        return instantiate({"_target_": path, "_partial_": True}).func
    except InstantiationException as error:
        cause: BaseException = error
        while cause.__cause__ is not None:  # the error of the module itself (a broken system module's)
            cause = cause.__cause__
        reason = (
            f"{type(cause).__name__}: {str(cause).splitlines()[0]}" if str(cause) else type(cause).__name__
        )
        raise ConfigError(f"{key}._target_", path, f"cannot be imported ({reason})") from None


def check_arguments(
    key: str, node: dict[str, Any], given: Collection[str] = (), complete: bool = True
) -> None:
    """Every key of a ``_target_`` node, and of every node nested in it, is a parameter of its target, and a node
    that is called in full (``complete``: not a partial) leaves no required parameter out; ``given`` are the
    parameters the caller passes itself (the objects built before it).

    Raises:
        ConfigError: ``<key>.<name>=value: no such argument of <target>; allowed: ...``, or the parameters missing.
    """
    target = _resolve(key, node["_target_"])
    name = getattr(target, "__qualname__", str(target))
    args = {k: v for k, v in node.items() if not k.startswith("_")}
    for arg, value in args.items():
        if isinstance(value, dict) and "_target_" in value:
            check_arguments(f"{key}.{arg}", value, complete=not value.get("_partial_", False))
    parameters = inspect.signature(target).parameters
    free = [p for p in parameters.values() if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
    if not any(p.kind is p.VAR_KEYWORD for p in parameters.values()):
        allowed = [p.name for p in free if p.name not in given]
        for arg, value in args.items():
            if arg not in parameters:
                raise ConfigError(
                    f"{key}.{arg}", value, f"no such argument of {name}; allowed: {', '.join(allowed)}"
                )
    missing = [p.name for p in free if p.default is p.empty and p.name not in args and p.name not in given]
    if complete and missing:
        raise ConfigError(key, ..., f"{name} needs {', '.join(missing)} (add them to the config)")


def _argument_error(group: str, node: dict[str, Any], error: BaseException) -> ConfigError | None:
    """A `ConfigError` for a constructor's refusal of an argument: its `ArgumentError` naming the group (also
    when Hydra wraps it while building a nested object), or a TypeError/ValueError while an argument's value is
    not of its parameter's annotated type (``env.damping=abc``: `mistyped`); None for anything else, a bug."""
    cause = error.__cause__ if isinstance(error, InstantiationException) else error
    if isinstance(cause, ArgumentError):
        return ConfigError(group, ..., str(cause).splitlines()[0])
    if isinstance(cause, TypeError | ValueError):
        found = mistyped(group, node)
        if found is not None:
            key, value, kind, target = found
            reason = str(cause).splitlines()[0] if str(cause) else type(cause).__name__
            return ConfigError(key, value, f"{describe(kind)} ({target}: {reason})")
    return None


def mistyped(key: str, node: dict[str, Any]) -> tuple[str, Any, Any, str] | None:
    """The first argument of a ``_target_`` node, or of a node nested in it, whose value is not of the type its
    parameter is annotated with, as (key, value, annotation, target name); None if every annotated one fits."""
    target = _resolve(key, node["_target_"])
    try:
        parameters = inspect.signature(target, eval_str=True).parameters
    except (NameError, TypeError, ValueError):  # annotations that cannot be evaluated say nothing
        return None
    for arg, value in node.items():
        if isinstance(value, dict) and "_target_" in value:
            found = mistyped(f"{key}.{arg}", value)
            if found is not None:
                return found
        elif arg in parameters and not fits(value, parameters[arg].annotation):
            name = getattr(target, "__qualname__", str(target))
            return f"{key}.{arg}", value, parameters[arg].annotation, name
    return None


def construct(group: str, node: Any, **kwargs: Any) -> Any:
    """Call the node's ``_target_`` with its arguments and ``kwargs`` (the objects built before it).

    Raises:
        ConfigError: naming the key, for an unknown target or argument (`check_arguments`), an argument the
            constructor refuses (an `ArgumentError`), or a TypeError/ValueError of the constructor while an
            argument is not of its annotated type. Any other error is a bug and propagates with its traceback.
    """
    args = _args(node)
    check_arguments(group, args, given=kwargs)
    try:
        return instantiate(args, _partial_=True, _convert_="all")(**kwargs)
    except (InstantiationException, TypeError, ValueError) as error:
        translated = _argument_error(group, args, error)
        if translated is None:
            raise
        raise translated from None


def build_task(node: Any) -> Any:
    """The task as a function of (ctx, tracker) with its config arguments bound, checked before any run exists."""
    args = _args(node)
    check_arguments("task", args, given=("ctx", "tracker"))
    return instantiate(args, _partial_=True, _convert_="all")


def build(cfg: DictConfig) -> Context:
    """Validate, seed and build env -> model -> optimizer -> explorer, in dependency order; every random stream
    of the run is spawned from one SeedSequence of the seed (`safelearn.seeding`)."""
    validate(cfg)
    torch.manual_seed(cfg.seed)
    streams = Streams(cfg.seed)
    env = construct("env", cfg.env)
    model = construct("model", cfg.model, env=env)
    horizon = cfg.horizon or env.max_episode_steps
    optimizer = None  # optimizer=none: exploration only (Experiment 1)
    if cfg.optimizer is not None and "_target_" in cfg.optimizer:
        optimizer = construct("optimizer", cfg.optimizer, env=env, streams=streams)
    constraint = ChanceConstraint(cfg.p, cfg.zeta, cfg.bound)  # the run's one chance constraint (3.7)
    explorer = construct(
        "explorer",
        cfg.explorer,
        env=env,
        model=model,
        constraint=constraint,
        seed=streams.integer("explorer"),
        optimizer=optimizer,
    )
    ctx = Context(
        env=env,
        model=model,
        explorer=explorer,
        optimizer=optimizer,
        constraint=constraint,
        streams=streams,
        seed=cfg.seed,
        lam=cfg.lam,
        episodes=cfg.episodes,
        horizon=int(horizon),
        config=to_container(cfg),
    )
    check = cfg.task.get("check")
    if check:
        get_method(check)(_args(cfg.task), ctx)  # raises ConfigError naming the task key
    return ctx


def run_tags(cfg: DictConfig) -> dict[str, Any]:
    """Tags that identify a run's kind: seed, task, and the short names of its env, model and explorer."""
    short = {g: str(cfg[g]._target_).rsplit(".", 1)[-1] for g in ("env", "model", "explorer")}
    return {"seed": cfg.seed, "task": cfg.task.name, **short}


def config_key(cfg: DictConfig) -> str:
    """Digest of what a run computes: the resolved config without ``tracking``/``paths``, and the code."""
    config = {k: v for k, v in to_container(cfg).items() if k not in _NOISE}
    results = Path(str(cfg.paths.results)).resolve()
    exclude = [str(results.relative_to(ROOT))] if results.is_relative_to(ROOT) else []
    code = tracking.code_version(ROOT, exclude=exclude)
    text = json.dumps({"config": config, "code": code}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def store_uri(cfg: DictConfig) -> str:
    return store.resolve_tracking_uri(cfg.tracking.uri, cfg.paths.mlflow_db)


def make_tracker(
    cfg: DictConfig,
    parent_run_id: str | None = None,
    run_name: str | None = None,
    tags: dict[str, Any] | None = None,
) -> tracking.Tracker:
    commit, dirty = tracking.git_commit(ROOT)
    return tracking.Tracker(
        store_uri(cfg),
        cfg.tracking.experiment,
        run_name=run_name or cfg.tracking.run_name,
        artifact_root=cfg.paths.artifacts,
        parent_run_id=parent_run_id,
        tags={**run_tags(cfg), "git_commit": commit, "git_dirty": dirty, **(tags or {})},
    )


def job_name(cfg: DictConfig) -> str | None:
    """``tracking.run_name``, else the job's overrides: only the swept ones in a multirun (``zeta=0.1``)."""
    if cfg.tracking.run_name or not HydraConfig.initialized():
        return cfg.tracking.run_name
    swept = os.environ.get(SWEPT_ENV)
    name = describe_overrides(HydraConfig.get().overrides.task, swept.split(",") if swept else None)
    return name or None


# What a closing line leads with after the safe successes: the metrics of unsafe states and of admitted unsafe
# pairs (not ``reject_unsafe``, a correct refusal).
VIOLATIONS = ("unsafe_visits", "unsafe_starts", "admit_unsafe", "oracle_violations")


def headline(metrics: dict[str, float], objective: str | None, count: int = 9) -> str:
    """Safety first: the metrics on safe success, then those on unsafe states (`VIOLATIONS`) (of the
    ``summary/*`` metrics, else of those beside the objective, ``next/pct/*``, else of all), then the objective,
    the successes and the rest, up to ``count`` in all (the safety ones always), ``key=value`` to 4 digits. So a
    success is never shown without its safe success."""
    lead = [objective] if objective in metrics else []
    family = objective.rsplit("/", 1)[0] + "/" if objective and "/" in objective else None
    others = [k for k in metrics if k not in lead]
    pool = (
        [k for k in others if k.startswith("summary/")]
        or [k for k in others if family and k.startswith(family)]
        or others
    )
    name = {k: k.rsplit("/", 1)[-1] for k in pool}
    safety = [k for k in pool if "safe_success" in name[k]]
    safety += [k for k in pool if any(word in name[k] for word in VIOLATIONS) and k not in safety]
    rest = sorted((k for k in pool if k not in safety), key=lambda k: not name[k].endswith("success"))
    shown = safety + lead + rest[: max(count - len(safety) - len(lead), 0)]
    return ", ".join(f"{k}={metrics[k]:.4g}" for k in shown)


def run(cfg: DictConfig) -> float:
    """One job: build everything (errors here create no run), then run the task under a tracker.

    In a multirun with ``tracking.resume`` a FINISHED run of the same `config_key` is copied instead of
    recomputed. Ends with one line on stdout: run id, name, status, headline metrics, the store.

    Returns:
        The task's objective metric (what a sweep would optimise), NaN if it has none.
    """
    signals.raise_on_signals()
    warning_lines.install()
    numerics.pin_threads()
    try:
        ctx = build(cfg)
        task = build_task(cfg.task)
    except ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None
    uri, parent, key = store_uri(cfg), os.environ.get(tracking.PARENT_ENV), config_key(cfg)
    earlier = store.find_run(uri, cfg.tracking.experiment, {"config_key": key}) if parent else None
    earlier = earlier if cfg.tracking.resume else None
    tags = {"config_key": key, **numerics.settings()}  # what the numbers depended on
    if earlier is not None:
        tags["resumed_from"] = earlier.data.tags.get("resumed_from", earlier.info.run_id)
    start, name = time.perf_counter(), job_name(cfg)
    tracker = make_tracker(cfg, parent_run_id=parent, run_name=name, tags=tags)
    try:
        with tracker:
            tracker.log_params(ctx.config)
            tracker.log_text(OmegaConf.to_yaml(cfg, resolve=True), "config.yaml")
            if earlier is None:
                metrics = task(ctx, tracker)  # the task logs its own metrics
            else:
                tracker.copy_from(earlier.info.run_id, skip=("config.yaml",))
                metrics = dict(earlier.data.metrics)
    except KeyboardInterrupt as stop:
        print(f"run {tracker.run_id} ({name}) ended KILLED by {stop}", file=sys.stderr, flush=True)
        raise
    objective = cfg.task.get("objective")
    how = f"reused {tags['resumed_from']}" if earlier is not None else f"{time.perf_counter() - start:.0f} s"
    print(
        f"run {tracker.run_id} ({name or cfg.task.name}) {tracker.status} [{how}]: "
        f"{headline(metrics, objective)} | store {uri}, experiment {cfg.tracking.experiment}",
        flush=True,
    )
    return float(metrics.get(objective, float("nan"))) if objective else float("nan")


def assemble(cfg: DictConfig, parent: tracking.Tracker) -> list[Any]:
    """After a multirun: hand the parent, its children and the objects of the sweep's first config (the system
    for the figures, the config as data) to the task's ``assemble`` function, if any.

    Returns:
        The parent's child runs (MLflow ``Run`` objects, by name: `experiments.app.store.child_runs`).
    """
    children = store.child_runs(parent.uri, parent.run_id)
    name = cfg.task.get("assemble")
    if name:
        get_method(name)(parent, children, build(cfg))
    return children
