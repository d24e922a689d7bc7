"""The config schema and its checks: bad input fails before any work starts, with one line naming the key.

The structured schema (`SafelearnConfig`, registered in Hydra's ConfigStore as ``safelearn_schema``) types the
top-level knobs, so a typo'd key or a wrong type fails at composition. `validate` checks the values (p in (0, 1),
ζ ≥ 0, λ ≥ 0, episodes ≥ 1, known names). `check_command_line` composes the config for every value of every
swept knob from the command line *before* Hydra launches anything, so ``python run.py p=1.5`` or a sweep with
one bad value exits non-zero with one line and creates no MLflow run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import InterpolationKeyError, OmegaConfBaseException

from safelearn.safety import BOUNDS

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"
GROUPS = ("env", "model", "explorer", "optimizer", "task", "tracking", "paths", "experiment")


class ConfigError(ValueError):
    """A config value outside its allowed set: ``key=value: what is allowed``."""

    def __init__(self, key: str, value: Any, allowed: str) -> None:
        super().__init__(f"{key}: {allowed}" if value is Ellipsis else f"{key}={value}: {allowed}")
        self.key, self.value, self.allowed = key, value, allowed


@dataclass
class TrackingConfig:
    uri: str | None = None
    experiment: str = "default"
    run_name: str | None = None


@dataclass
class PathsConfig:
    root: str = "."
    mlflow_db: str = "mlflow.db"
    artifacts: str = "mlartifacts"
    results: str = "results"
    outputs: str = "outputs"
    multirun: str = "multirun"


@dataclass
class SafelearnConfig:
    """Top-level schema; the group nodes (env, model, ...) are free-form `_target_` configs."""

    seed: int = 0
    p: float = 0.95
    zeta: float = 0.1
    lam: float = 0.0
    episodes: int = 2
    horizon: int | None = None
    bound: str = "cantelli"
    env: Any = None
    model: Any = None
    explorer: Any = None
    optimizer: Any = None
    task: Any = None
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)


def register_schema() -> None:
    """Register the schema under the name the primary config's defaults list uses."""
    ConfigStore.instance().store(name="safelearn_schema", node=SafelearnConfig)


def group_options(group: str) -> list[str]:
    """The config names available in a group folder of conf/."""
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


def _finite(x: float) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def validate(cfg: DictConfig) -> None:
    """Raise `ConfigError` for the first knob outside its allowed set."""
    if not (_finite(cfg.p) and 0.0 < cfg.p < 1.0):
        raise ConfigError("p", cfg.p, "must be in the open interval (0, 1)")
    if not (_finite(cfg.zeta) and cfg.zeta >= 0.0):
        raise ConfigError("zeta", cfg.zeta, "must be a finite number >= 0")
    if not (_finite(cfg.lam) and cfg.lam >= 0.0):
        raise ConfigError("lam", cfg.lam, "must be a finite number >= 0")
    if cfg.episodes < 1:
        raise ConfigError("episodes", cfg.episodes, "must be an integer >= 1")
    if cfg.horizon is not None and cfg.horizon < 1:
        raise ConfigError("horizon", cfg.horizon, "must be null or an integer >= 1")
    if cfg.seed < 0:
        raise ConfigError("seed", cfg.seed, "must be an integer >= 0")
    if cfg.bound not in BOUNDS:
        raise ConfigError("bound", cfg.bound, f"allowed: {', '.join(BOUNDS)}")
    for group in ("env", "model", "explorer", "task"):
        node = cfg.get(group)
        if node is None or "_target_" not in node:
            raise ConfigError(
                group, node, f"needs a config with _target_; allowed: {', '.join(group_options(group))}"
            )
    _check_resolves(cfg)


def _check_resolves(cfg: DictConfig) -> None:
    """Every interpolation resolves; a task reading geometry the system's YAML lacks is named as such."""
    try:
        OmegaConf.to_container(cfg, resolve=True)
    except InterpolationKeyError as error:
        missing = str(error).split("'")[1] if "'" in str(error) else str(error)
        if missing.startswith("env.geometry"):
            system = str(cfg.env._target_).rsplit(".", 1)[-1]
            raise ConfigError(
                "env",
                system,
                f"task {cfg.task.get('name', '?')} needs {missing}, which this system's conf/env YAML does not "
                "define (add it under `geometry:`)",
            ) from None
        raise ConfigError("config", missing, "interpolation key not found") from None
    except OmegaConfBaseException as error:
        raise ConfigError("config", ..., _describe(error)) from None


def _sweep_values(override: Any) -> list[Any]:
    """The values an override takes: one for a plain override, each element for a choice/range sweep."""
    if override.is_sweep_override():
        return list(override.sweep_iterator())
    return [override.value()]


def _describe(error: Exception) -> str:
    lines = [ln.strip() for ln in str(error).splitlines() if ln.strip()]
    return next((ln for ln in lines if "not in struct" in ln or "could not be converted" in ln), lines[0])


def sweep_overrides(overrides: list[str]) -> list[str]:
    """The overrides of a multirun: the command line plus the experiment file's ``hydra.sweeper.params`` for
    keys the command line does not set (Hydra merges them the same way)."""
    register_schema()
    parsed = OverridesParser.create().parse_overrides(overrides)
    first = [f"{o.get_key_element()}={_first(o)}" for o in parsed]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        try:
            cfg = compose(config_name="config", overrides=first, return_hydra_config=True)
        except (HydraException, OmegaConfBaseException) as error:
            raise _composition_error(error, first) from None
        node = cfg.hydra.sweeper.get("params")
        params = OmegaConf.to_container(node) if node is not None else {}
    given = {o.split("=", 1)[0].lstrip("+~") for o in overrides}
    return overrides + [f"{k}={v}" for k, v in params.items() if k not in given]


def check_command_line(overrides: list[str]) -> list[DictConfig]:
    """Compose the config for every value of every override and validate each (for a multirun, pass
    `sweep_overrides`).

    Returns:
        The composed configs, the first one with every sweep at its first value.

    Raises:
        ConfigError: naming the offending key and value, before anything runs.
    """
    register_schema()
    parsed = OverridesParser.create().parse_overrides(overrides)
    user = [o for o in parsed if not o.key_or_group.startswith("hydra")]
    for o in user:
        key = o.key_or_group
        if key in GROUPS and not o.is_delete():
            for value in _sweep_values(o):
                if str(value) not in group_options(key):
                    allowed = ", ".join(group_options(key))
                    raise ConfigError(key, value, f"unknown {key}; allowed: {allowed}")
    base = [f"{o.get_key_element()}={_first(o)}" for o in user]
    variants = [base]
    for i, o in enumerate(user):
        if o.is_sweep_override():
            for value in _sweep_values(o)[1:]:
                variant = list(base)
                variant[i] = f"{o.get_key_element()}={value}"
                variants.append(variant)
    composed = []
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for variant in variants:
            try:
                cfg = compose(config_name="config", overrides=variant)
            except (HydraException, OmegaConfBaseException) as error:
                raise _composition_error(error, variant) from None
            validate(cfg)
            composed.append(cfg)
    return composed


def _first(override: Any) -> Any:
    value = _sweep_values(override)[0]
    return "null" if value is None else value


def _composition_error(error: Exception, overrides: list[str]) -> ConfigError:
    outer = str(error)
    if error.__cause__ is not None:
        error = error.__cause__  # type: ignore[assignment]
    text = f"{outer}\n{error}"
    for item in overrides:
        key, _, value = item.partition("=")
        bare = key.lstrip("+~")
        if f"'{bare}'" in text or f"full_key: {bare}\n" in f"{text}\n":
            if any(
                s in text for s in ("not in struct", "Could not append", "Could not override", "not in '")
            ):
                known = ", ".join(f.name for f in SafelearnConfig.__dataclass_fields__.values())
                if "." in key:
                    return ConfigError(key, value, f"no such config key ({_describe(error)})")
                return ConfigError(key, value, f"no such config key; top-level keys: {known}")
            return ConfigError(key, value, _describe(error))
    return ConfigError("config", " ".join(overrides), _describe(error))


def to_container(cfg: DictConfig) -> dict[str, Any]:
    """The resolved config as plain dicts and lists."""
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
