"""The baselines' config (``conf/baselines.yaml``): composition with Hydra, checks, and the systems it names.

`load` composes the file with command-line overrides (Hydra's grammar: ``seeds=[0]``, ``system.pendulum.
penalty=50``; an unknown key is refused); `validate` checks every selected value before any work, raising a
`ConfigError` (``key=value: what is allowed``) that the runner prints as one line with exit status 2.
A system's barriers, start box, evaluation grid and success rule (``success_return``, ``hold``) come from its own
``conf/env/<env>.yaml`` (`SystemSpec`): nothing of the systems is repeated here. The system behind a gymnasium id
that is not a safelearn system is the library's adapter (`safelearn.wrappers.ADAPTERS`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

import safelearn  # noqa: F401  (registers the safelearn systems with gymnasium)
from experiments.app.schema import CONF_DIR
from experiments.errors import ConfigError
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.wrappers import SafetyFilter, system_of

ALGORITHMS = ("sac", "ppo")
VARIANTS = ("unconstrained", "penalty", "shielded")
REPLAY_ACTIONS = ("applied", "proposed")


def load(overrides: Sequence[str]) -> DictConfig:
    """``conf/baselines.yaml`` with the overrides applied, resolved; a bad override is a `ConfigError` (also one
    that adds a key, ``+key=value``: what the runner reads is the file's blocks)."""
    for override in overrides:
        if override.startswith("+"):
            key, _, value = override.partition("=")
            raise ConfigError(
                key,
                value,
                "a key cannot be added on the command line; a new system or algorithm setting is a "
                "block in conf/baselines.yaml (docs/operations.md, 'make baselines')",
            )
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            cfg = compose("baselines", overrides=list(overrides))
        OmegaConf.resolve(cfg)
    except (HydraException, OmegaConfBaseException) as error:
        reason = str(error).splitlines()[0]
        if "To append to your config" in str(error):
            reason = f"{reason.rstrip('.')}: no such key in conf/baselines.yaml"
        raise ConfigError("overrides", ..., reason) from None
    return cfg


def _names(cfg: DictConfig, key: str, allowed: Sequence[str]) -> None:
    value = cfg[key]
    if not OmegaConf.is_list(value) or not value or any(v not in allowed for v in value):
        raise ConfigError(key, value, f"a non-empty list of {', '.join(allowed)}")


def _integer(key: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(key, value, f"an integer >= {low}")


def validate(cfg: DictConfig) -> None:
    """Check what a run of this config would use; raises `ConfigError` naming the first bad key."""
    _names(cfg, "systems", list(cfg.system))
    _names(cfg, "algorithms", [a for a in ALGORITHMS if a in cfg.algorithm])
    _names(cfg, "variants", VARIANTS)
    if not OmegaConf.is_list(cfg.seeds) or not cfg.seeds:
        raise ConfigError("seeds", cfg.seeds, "a non-empty list of integers >= 0")
    for seed in cfg.seeds:
        _integer("seeds", seed, 0)
    _integer("jobs", cfg.jobs, 1)
    if not isinstance(cfg.merge, bool):
        raise ConfigError("merge", cfg.merge, "true or false")
    for name in cfg.systems:
        node, key = cfg.system[name], f"system.{name}"
        if not (isinstance(node.penalty, int | float) and math.isfinite(node.penalty) and node.penalty >= 0):
            raise ConfigError(f"{key}.penalty", node.penalty, "a finite number >= 0")
        _integer(f"{key}.eval_every", node.eval_every, 1)
        for algorithm in cfg.algorithms:
            _integer(f"{key}.budget.{algorithm}", node.budget.get(algorithm), 1)
            if "shielded" in cfg.variants:
                _integer(f"{key}.shielded.budget.{algorithm}", node.shielded.budget.get(algorithm), 1)
            if name not in cfg.algorithm[algorithm]:
                raise ConfigError(f"algorithm.{algorithm}", ..., f"no hyperparameters for system {name}")
            _integer(f"algorithm.{algorithm}.{name}.n_envs", cfg.algorithm[algorithm][name].n_envs, 1)
        spec = SystemSpec.from_config(cfg, name)  # the env file exists
        if "shielded" in cfg.variants:
            spec.check_filter()
            cost = spec.intervention
            if not (isinstance(cost, int | float) and math.isfinite(cost) and cost >= 0):
                raise ConfigError(f"{key}.shielded.intervention", cost, "a finite number >= 0")
            if spec.replay_action not in REPLAY_ACTIONS:
                allowed = ", ".join(REPLAY_ACTIONS)
                raise ConfigError(f"{key}.shielded.replay_action", spec.replay_action, f"allowed: {allowed}")


@dataclass(frozen=True)
class SystemSpec:
    """One system as the baselines see it.

    Attributes:
        name: the key under ``system``.
        gym_id: the gymnasium id trained on.
        env_args: the safelearn system's constructor arguments (``_target_`` included), from its YAML.
        grid: the evaluation grid counts, ``geometry.evaluation.grid`` of its YAML.
        centre: the start box's centre is one more start (``geometry.evaluation.centre``, default false).
        success_return: the return that counts as success from a start (None: the goal decides).
        hold: success holds the goal over the last ``hold`` steps (None: reaching it is enough).
        penalty: the penalty per unsafe step of the "penalty" variant.
        eval_every: training steps between grid evaluations.
        filter_args: `SafetyFilter`'s keyword arguments of the "shielded" variant (empty: its defaults).
        replay_action: what a shielded off-policy agent (SAC) stores in its replay buffer: "applied", the action
            the filter applied, or "proposed", the actor's own (PPO learns on-policy from its own either way).
        intervention: the shielded agent's penalty per filter intervention, times its size (`SafetyCost`).
    """

    name: str
    gym_id: str
    env_args: dict[str, Any]
    grid: tuple[int, ...]
    centre: bool
    success_return: float | None
    hold: int | None
    penalty: float
    eval_every: int
    filter_args: dict[str, Any]
    replay_action: str = "proposed"
    intervention: float = 0.0

    @classmethod
    def from_config(cls, cfg: DictConfig, name: str) -> SystemSpec:
        node = cfg.system[name]
        path = CONF_DIR / "env" / f"{node.env}.yaml"
        if not path.is_file():
            raise ConfigError(f"system.{name}.env", node.env, f"no file {path}")
        env = OmegaConf.load(path)
        args = {k: v for k, v in OmegaConf.to_container(env, resolve=True).items() if k != "geometry"}
        evaluation = env.geometry.evaluation
        target, hold = evaluation.get("success_return"), evaluation.get("hold")  # None: the goal decides
        shielded = node.get("shielded") or {}
        return cls(
            name=name,
            gym_id=str(node.gym_id),
            env_args=args,
            grid=tuple(int(c) for c in evaluation.grid),
            centre=bool(evaluation.get("centre", False)),
            success_return=None if target is None else float(target),
            hold=None if hold is None else int(hold),
            penalty=float(node.penalty),
            eval_every=int(node.eval_every),
            filter_args=OmegaConf.to_container(shielded.get("filter") or OmegaConf.create({})),
            replay_action=str(shielded.get("replay_action", "proposed")),
            intervention=shielded.get("intervention", 0.0),
        )

    def reference(self) -> ControlAffineEnv:
        """The safelearn system behind the training environment (the environment itself for a safelearn id, the
        library's adapter of any other): its barriers, goal and start grid judge every baseline."""
        return system_of(self.env_factory()())

    def shielded(self, env: gymnasium.Env, seed: int) -> SafetyFilter:
        """``env`` behind the safety filter of the "shielded" variant (its seed data drawn with ``seed``)."""
        return SafetyFilter(env, seed=seed, **self.filter_args)

    def check_filter(self) -> None:
        """Raise a `ConfigError` if `SafetyFilter` refuses ``shielded.filter`` (checked before any work)."""
        try:
            SafetyFilter.check_arguments(**self.filter_args)
        except (ArgumentError, TypeError) as error:
            raise ConfigError(f"system.{self.name}.shielded.filter", self.filter_args, str(error)) from None

    def env_factory(self) -> Callable[[], gymnasium.Env]:
        """Builds the training environment: a safelearn id with the YAML's arguments, any other id as is (the
        unsafe-cost and safety-filter wrappers are added by the job)."""
        kwargs = {k: v for k, v in self.env_args.items() if k != "_target_"}
        if not self.gym_id.startswith("safelearn/"):
            kwargs = {}
        return lambda: gymnasium.make(self.gym_id, **kwargs)

    def starts(self) -> torch.Tensor:
        """(k, n) the evaluation grid of the start box (and its centre, if the system's YAML says so)."""
        return self.reference().start_grid(self.grid, centre=self.centre)
