"""The baselines' config (``conf/baselines.yaml``): composition with Hydra, checks, and the systems it names.

`load` composes the file with command-line overrides (Hydra's grammar: ``seeds=[0]``, ``system.pendulum.
penalty=50``; an unknown key is refused); `validate` checks every selected value before any work, raising a
`ConfigError` (``key=value: what is allowed``) that the runner prints as one line with exit status 2.
A system's barrier, start box, evaluation grid and success return come from its own ``conf/env/<env>.yaml``
(`SystemSpec`): nothing of the systems is repeated here.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium
import numpy as np
from hydra import compose, initialize_config_dir
from hydra.errors import HydraException
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

import safelearn  # noqa: F401  (registers the safelearn systems with gymnasium)
from experiments.app.schema import CONF_DIR
from experiments.errors import ConfigError
from safelearn.envs.base import ControlAffineEnv

ALGORITHMS = ("sac", "ppo")
VARIANTS = ("unconstrained", "penalty")


def load(overrides: Sequence[str]) -> DictConfig:
    """``conf/baselines.yaml`` with the overrides applied, resolved; a bad override is a `ConfigError` (also one
    that adds a key, ``+key=value``: nothing would read it)."""
    for override in overrides:
        if override.startswith("+"):
            key, _, value = override.partition("=")
            raise ConfigError(key, value, "adds a key that nothing in conf/baselines.yaml reads")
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
    for name in cfg.systems:
        node, key = cfg.system[name], f"system.{name}"
        if not (isinstance(node.penalty, int | float) and math.isfinite(node.penalty) and node.penalty >= 0):
            raise ConfigError(f"{key}.penalty", node.penalty, "a finite number >= 0")
        _integer(f"{key}.eval_every", node.eval_every, 1)
        for algorithm in cfg.algorithms:
            _integer(f"{key}.budget.{algorithm}", node.budget.get(algorithm), 1)
            if name not in cfg.algorithm[algorithm]:
                raise ConfigError(f"algorithm.{algorithm}", ..., f"no hyperparameters for system {name}")
            _integer(f"algorithm.{algorithm}.{name}.n_envs", cfg.algorithm[algorithm][name].n_envs, 1)
        SystemSpec.from_config(cfg, name)  # the env file exists


@dataclass(frozen=True)
class SystemSpec:
    """One system as the baselines see it.

    Attributes:
        name: the key under ``system``.
        gym_id: the gymnasium id trained on.
        env_args: the safelearn system's constructor arguments (``_target_`` included), from its YAML.
        grid: the evaluation grid counts, ``geometry.evaluation.grid`` of its YAML.
        success_return: the return that counts as success from a start (None: the goal decides).
        penalty: the penalty per unsafe step of the "penalty" variant.
        eval_every: training steps between grid evaluations.
    """

    name: str
    gym_id: str
    env_args: dict[str, Any]
    grid: tuple[int, ...]
    success_return: float | None
    penalty: float
    eval_every: int

    @classmethod
    def from_config(cls, cfg: DictConfig, name: str) -> SystemSpec:
        node = cfg.system[name]
        path = CONF_DIR / "env" / f"{node.env}.yaml"
        if not path.is_file():
            raise ConfigError(f"system.{name}.env", node.env, f"no file {path}")
        env = OmegaConf.load(path)
        args = {k: v for k, v in OmegaConf.to_container(env, resolve=True).items() if k != "geometry"}
        target = env.geometry.evaluation.get("success_return")  # None: the goal decides
        success_return = None if target is None else float(target)
        return cls(
            name=name,
            gym_id=str(node.gym_id),
            env_args={**args, **OmegaConf.to_container(node.env_overrides)},
            grid=tuple(int(c) for c in env.geometry.evaluation.grid),
            success_return=success_return,
            penalty=float(node.penalty),
            eval_every=int(node.eval_every),
        )

    def reference(self) -> ControlAffineEnv:
        """The safelearn system: its barrier, goal and start grid judge every baseline."""
        return instantiate(self.env_args)

    def env_factory(self) -> Callable[[], gymnasium.Env]:
        """Builds the training environment: a safelearn id with the YAML's arguments, any other id as is."""
        kwargs = {k: v for k, v in self.env_args.items() if k != "_target_"}
        if not self.gym_id.startswith("safelearn/"):
            kwargs = {}
        return lambda: gymnasium.make(self.gym_id, **kwargs)

    def starts(self) -> np.ndarray:
        """(k, n) the evaluation grid of the start box."""
        return self.reference().start_grid(self.grid).numpy()
