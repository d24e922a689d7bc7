"""The config schema and its checks: bad input fails before any work starts, with one line naming the key.

The structured schema (`SafelearnConfig`, registered in Hydra's ConfigStore as ``safelearn_schema``) types the
top-level knobs, so a typo'd key or a wrong type fails at composition. Hydra's ``+key=value`` append bypasses
the schema, so `validate` also refuses keys the schema does not have (top level, ``tracking``, ``paths``), then
checks the values (p in (0, 1), and p > 0.5 with ``bound=gaussian``, ζ ≥ 0, λ ≥ 0, episodes ≥ 1, known names, a
non-empty experiment name). For the free-form group nodes (env, model, explorer, task) an override must keep the
kind of the group file's value (a number stays a number), and ``+task.KEY`` must be a parameter the task names
(a task reads only the keys of its file); the constructors check the rest when the runner builds them.
`check_command_line` composes the config for every value of every swept knob from the command line *before*
Hydra launches anything, so ``python run.py p=1.5`` or a sweep with one bad value exits non-zero with one line
and creates no MLflow run.
"""

from __future__ import annotations

import inspect
import math
import re
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.utils import setup_globals
from hydra.errors import HydraException
from hydra.utils import get_method
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import InterpolationKeyError, OmegaConfBaseException

from experiments.errors import ConfigError
from safelearn.safety import BOUNDS

CONF_DIR = Path(__file__).resolve().parents[2] / "conf"
GROUPS = ("env", "model", "explorer", "optimizer", "task", "tracking", "paths", "experiment")
BUILT = ("env", "model", "explorer", "task")  # free-form nodes, each one `_target_` with its arguments


@dataclass
class TrackingConfig:
    uri: str | None = None
    experiment: str = "default"
    run_name: str | None = None
    resume: bool = True  # a multirun job reuses a FINISHED run of the same config and code (runner.run)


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


def _field_names(schema: type) -> list[str]:
    return [f.name for f in fields(schema)]


def unknown_keys(cfg: DictConfig) -> None:
    """Refuse keys the schema does not have: Hydra's ``+key=value`` adds them past the struct check."""
    known = _field_names(SafelearnConfig)
    for key in cfg:
        if key not in known:
            raise ConfigError(str(key), cfg[key], f"no such config key; top-level keys: {', '.join(known)}")
    for name, schema in (("tracking", TrackingConfig), ("paths", PathsConfig)):
        allowed = _field_names(schema)
        for key in cfg[name]:
            if key not in allowed:
                raise ConfigError(
                    f"{name}.{key}", cfg[name][key], f"no such config key; {name} keys: {', '.join(allowed)}"
                )


def validate(cfg: DictConfig) -> None:
    """Raise `ConfigError` for the first key the schema does not have or the first knob outside its allowed set."""
    unknown_keys(cfg)
    if not (_finite(cfg.p) and 0.0 < cfg.p < 1.0):
        raise ConfigError("p", cfg.p, "must be in the open interval (0, 1)")
    if cfg.bound == "gaussian" and not cfg.p > 0.5:
        raise ConfigError(
            "p", cfg.p, "with bound=gaussian must be > 0.5 (Φ⁻¹(p) <= 0 admits more when less sure)"
        )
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
    if not (isinstance(cfg.tracking.experiment, str) and cfg.tracking.experiment.strip()):
        raise ConfigError("tracking.experiment", repr(cfg.tracking.experiment), "must be a non-empty name")
    for group in BUILT:
        node = cfg.get(group)
        if node is None or "_target_" not in node:
            raise ConfigError(
                group, node, f"needs a config with _target_; allowed: {', '.join(group_options(group))}"
            )
    _check_resolves(cfg)


_GEOMETRY = re.compile(r"\$\{(env\.geometry\.[\w.]+)\}")
_ABSENT = object()


def _missing_geometry(cfg: DictConfig) -> list[str]:
    """Every ``env.geometry`` key that the config's interpolations read and the system's YAML lacks, in order."""
    raw = OmegaConf.to_container(cfg, resolve=False)
    found: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for value in node.values():
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)
        elif isinstance(node, str):
            found.extend(_GEOMETRY.findall(node))

    walk({k: v for k, v in raw.items() if k != "env"})
    return [key for key in dict.fromkeys(found) if OmegaConf.select(cfg, key, default=_ABSENT) is _ABSENT]


def _check_resolves(cfg: DictConfig) -> None:
    """Every interpolation resolves; a task or optimiser reading geometry the system's YAML lacks is refused with
    every missing key named."""
    missing = _missing_geometry(cfg)
    if missing:
        system = str(cfg.env._target_).rsplit(".", 1)[-1]
        raise ConfigError(
            "env",
            system,
            f"task {cfg.task.get('name', '?')} needs {', '.join(missing)}, which this system's conf/env YAML "
            "does not define (add them under `geometry:`)",
        )
    try:
        OmegaConf.to_container(cfg, resolve=True)
    except InterpolationKeyError as error:
        missing_key = str(error).split("'")[1] if "'" in str(error) else str(error)
        raise ConfigError("config", missing_key, "interpolation key not found") from None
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


def _compose_with_hydra(overrides: list[str]) -> DictConfig:
    """The config with its ``hydra`` node, every sweep at its first value."""
    register_schema()
    setup_globals()  # the ${now:...} resolver of the output directories
    parsed = OverridesParser.create().parse_overrides(overrides)
    first = [f"{o.get_key_element()}={_first(o)}" for o in parsed]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        try:
            return compose(config_name="config", overrides=first, return_hydra_config=True)
        except (HydraException, OmegaConfBaseException) as error:
            raise _composition_error(error, first) from None


def sweep_overrides(overrides: list[str]) -> list[str]:
    """The overrides of a multirun: the command line plus the experiment file's ``hydra.sweeper.params`` for
    keys the command line does not set (Hydra merges them the same way)."""
    node = _compose_with_hydra(overrides).hydra.sweeper.get("params")
    params = OmegaConf.to_container(node) if node is not None else {}
    given = {o.split("=", 1)[0].lstrip("+~") for o in overrides}
    return overrides + [f"{k}={v}" for k, v in params.items() if k not in given]


def output_dir(overrides: list[str], multirun: bool) -> tuple[str, Path]:
    """The Hydra output directory of the command line, as (key, path): ``hydra.sweep.dir`` for a multirun, else
    ``hydra.run.dir``."""
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    return key, Path(str(OmegaConf.select(_compose_with_hydra(overrides), key)))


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
        inner = [o for o in user if "." in o.key_or_group and o.key_or_group.split(".", 1)[0] in BUILT]
        defaults = [b for b, o in zip(base, user, strict=True) if o not in inner]
        files = compose(config_name="config", overrides=defaults) if inner else composed[0]
    for o in inner:
        if not o.is_delete():
            _check_node_override(o, files, composed[0])
    return composed


def _kind(value: Any) -> str | None:
    """The kind of a config value an override must keep: None (anything goes) for null and interpolations."""
    if value is None or (isinstance(value, str) and "${" in value):
        return None
    for kind, types in (("a boolean", bool), ("a number", int | float), ("a string", str), ("a list", list)):
        if isinstance(value, types):
            return kind
    return "a mapping"


def _same_kind(default: Any, value: Any) -> bool:
    kinds = (_kind(default), _kind(value))
    if None in kinds or kinds[0] != kinds[1]:
        return None in kinds
    if kinds[0] == "a list" and default and value:
        return all(_same_kind(default[0], v) for v in value)
    return True


def _check_node_override(override: Any, files: DictConfig, cfg: DictConfig) -> None:
    """An override inside a group node keeps the kind of the file's value; ``+task.KEY`` must be a parameter
    the task function names."""
    key = override.key_or_group
    if override.is_add():
        node, name = key.rsplit(".", 1)
        target = OmegaConf.select(cfg, f"{node}._target_")
        if node == "task" and target and name not in inspect.signature(get_method(target)).parameters:
            raise ConfigError(
                key,
                override.value(),
                f"no such task parameter; the task reads the keys of conf/task/{cfg.task.name}.yaml",
            )
        return
    default = OmegaConf.to_container(files, resolve=True)
    for part in key.split("."):
        default = default.get(part) if isinstance(default, dict) else None
    for value in _sweep_values(override):
        if not _same_kind(default, value):
            kind = _kind(default)
            if kind == "a list" and default:
                kind = f"a list of {_kind(default[0])}s".replace("a list of a ", "a list of ")
            raise ConfigError(key, value, f"must be {kind}, like the default {default!r}")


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


def describe_overrides(overrides: Sequence[str], keys: Collection[str] | None = None) -> str:
    """A run's name from its command line: ``exp1 model=oracle zeta=0.01,0.1`` (the experiment by its name,
    Hydra's settings and where runs are stored left out); with ``keys``, only the overrides of those keys (a
    sweep's job: ``zeta=0.1``)."""
    words = []
    for item in overrides:
        key, _, value = item.partition("=")
        bare = key.lstrip("+~")
        where = bare.split(".", 1)[0].split("/", 1)[0] in ("hydra", "tracking", "paths")
        if where or (keys is not None and bare not in keys):
            continue
        words.append(value if bare == "experiment" else item.lstrip("+"))
    return " ".join(words)


def swept_keys(overrides: Sequence[str]) -> list[str]:
    """The keys of the overrides that take more than one value (``zeta=0.1,1``, ``seed=range(3)``)."""
    parsed = OverridesParser.create().parse_overrides(list(overrides))
    return [o.key_or_group for o in parsed if o.is_sweep_override()]


def to_container(cfg: DictConfig) -> dict[str, Any]:
    """The resolved config as plain dicts and lists."""
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
