"""A composed config is checked before any work: the schema's verdict in one line, then what a type cannot say.

Hydra and OmegaConf check the keys and types of everything the schema types (`experiments.app.schema`); their
exceptions carry the key, the value and the schema type, from which `composition_error` writes one line:
``task.on_infeasible=1: allowed: skip, apply``. Hydra's ``+key=value`` adds a key past the struct check, so
`validate` also refuses a key a typed node's schema does not have, then checks the knobs' ranges (p in (0, 1),
and p > 0.5 with ``bound=gaussian``, ζ ≥ 0, λ ≥ 0, episodes ≥ 1, ...), that every built group has a
``_target_``, and that every interpolation resolves (a task reading geometry the system's YAML lacks is refused
with every missing key named). The constructor nodes' values are their constructors' to check (the runner).
"""

from __future__ import annotations

import collections.abc
import dataclasses
import math
import re
import types
import typing
from enum import Enum
from typing import Any

from hydra.errors import MissingConfigException, OverrideParseException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import (
    ConfigAttributeError,
    ConfigKeyError,
    InterpolationResolutionError,
    MissingMandatoryValue,
    OmegaConfBaseException,
    ValidationError,
)

from experiments.app.schema import group_options
from experiments.errors import ConfigError

BUILT = ("env", "model", "explorer", "task")  # nodes that must name a `_target_`
SEQUENCES = (list, tuple, collections.abc.Sequence)  # the annotations of a config list
_GEOMETRY = re.compile(r"\$\{(env\.geometry\.[\w.]+)\}")
_ABSENT = object()


def describe(kind: Any) -> str:
    """What a schema type allows, as the end of a one-line message: ``must be an integer``, ``allowed: a, b``,
    ``must be null or a list of numbers``."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType) and type(None) in args:
        (inner,) = [a for a in args if a is not type(None)]
        text = describe(inner)
        if text.startswith("allowed: "):
            return text.replace("allowed: ", "allowed: null, ", 1)
        return text.replace("must be ", "must be null or ", 1)
    if isinstance(kind, type) and issubclass(kind, Enum):
        return f"allowed: {', '.join(str(m.value) for m in kind)}"
    if typing.get_origin(kind) in SEQUENCES:
        return f"must be a list of {_plural(args[0] if args else Any)}"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return f"must be {names.get(kind, getattr(kind, '__name__', kind))}"


def fits(value: Any, kind: Any) -> bool:
    """Whether a config value is of an annotated type, as far as the type says: numbers, integers, booleans,
    strings, None, their unions and lists; an int is a number; any other annotation (an array, a class) fits."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        return any(fits(value, a) for a in args)
    if typing.get_origin(kind) in SEQUENCES:
        items = [a for a in args if a is not Ellipsis]
        return isinstance(value, list | tuple) and all(fits(v, items[0] if items else Any) for v in value)
    if kind is type(None) or kind is None:
        return value is None
    if kind is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, kind) if kind in (bool, str) else True


def _plural(kind: Any) -> str:
    return {int: "integers", float: "numbers", str: "strings", bool: "booleans"}.get(kind, "values")


def _fields(schema: Any) -> list[str]:
    return [f.name for f in dataclasses.fields(schema) if not f.name.startswith("_")]


def _schema_type(error: OmegaConfBaseException) -> Any:
    """The schema type of the node an OmegaConf error is about (a list element's reference type is its list's)."""
    if dataclasses.is_dataclass(error.object_type) and isinstance(error.key, str):
        return typing.get_type_hints(error.object_type).get(error.key)
    return error.ref_type


def composition_error(error: Exception, given: dict[str, str]) -> ConfigError:
    """One line for an error Hydra raised composing the config; ``given`` maps each overridden key to the value
    written on the command line (shown as written)."""
    if isinstance(error, MissingConfigException):
        group, _, value = (error.missing_cfg_file or "").rpartition("/")
        allowed = ", ".join(sorted(error.options or []))
        return ConfigError(group or "config", value, f"unknown {group}; allowed: {allowed}")
    if isinstance(error, OverrideParseException):
        return ConfigError("overrides", ..., f"not a Hydra override ({str(error).splitlines()[0]})")
    cause = error.__cause__ if isinstance(error.__cause__, OmegaConfBaseException) else error
    if isinstance(cause, OmegaConfBaseException):
        return schema_error(cause, given)
    return ConfigError("config", ..., str(error).splitlines()[0])


def schema_error(error: OmegaConfBaseException, given: dict[str, str]) -> ConfigError:
    """One line for an OmegaConf error, from its key, value and schema type (never from its message text)."""
    element = error.object_type is list
    key = str(error.full_key).rsplit("[", 1)[0] if element else str(error.full_key)
    value = given.get(key, error.value)
    if isinstance(error, ConfigKeyError | ConfigAttributeError):
        node = key.rpartition(".")[0]
        known = _fields(error.object_type) if dataclasses.is_dataclass(error.object_type) else None
        parent = error.parent_node if isinstance(error.parent_node, DictConfig) else {}
        if known is None and parent:  # a constructor node: its YAML's keys
            known = [str(k) for k in parent if not str(k).startswith("_")]
        where = f"; {node or 'top-level'} keys: {', '.join(known)}" if known else ""
        merged = next((k for k in sorted(given, key=len, reverse=True) if key.startswith(f"{k}.")), None)
        if merged is not None:  # a key inside a dict override: that override merges into the existing node
            where = f" (written in {merged}={given[merged]}, which merges into the node){where}"
            value = ...
        if "_target_" in parent and "." in node:  # another class has other arguments: replace, not merge
            where += f"; to replace the node: '~{node}' '+{node}={{_target_: ..., ...}}'"
        return ConfigError(key, value, f"no such config key{where}")
    if isinstance(error, ValidationError):
        return ConfigError(key, value, describe(_schema_type(error)))
    if isinstance(error, InterpolationResolutionError):
        return ConfigError(key, ..., f"its interpolation does not resolve ({str(error).splitlines()[0]})")
    return ConfigError(key or "config", ..., str(error).splitlines()[0])


def unknown_keys(cfg: DictConfig) -> None:
    """Refuse a key that the schema of its node does not have (Hydra's ``+key=value`` adds them past the struct
    check): the top level and every typed node under it (tracking, paths, task)."""
    nodes = [("", cfg)] + [(f"{k}.", v) for k, v in cfg.items_ex(resolve=False) if isinstance(v, DictConfig)]
    for prefix, node in nodes:
        schema = OmegaConf.get_type(node)
        if not dataclasses.is_dataclass(schema):
            continue
        known = [f.name for f in dataclasses.fields(schema)]
        for key, value in node.items_ex(resolve=False):  # unresolved: `_check_resolves` names what does not
            if key not in known:
                where = prefix.rstrip(".") or "top-level"
                allowed = f"no such config key; {where} keys: {', '.join(_fields(schema))}"
                raise ConfigError(f"{prefix}{key}", value, allowed)


def _finite(x: float) -> bool:
    return isinstance(x, int | float) and math.isfinite(x)


def validate(cfg: DictConfig) -> None:
    """Raise `ConfigError` for the first key no schema has, knob outside its range, or unresolvable key."""
    unknown_keys(cfg)
    _check_resolves(cfg)
    if not (_finite(cfg.p) and 0.0 < cfg.p < 1.0):
        raise ConfigError("p", cfg.p, "must be in the open interval (0, 1)")
    if cfg.bound == "gaussian" and not cfg.p > 0.5:
        raise ConfigError(
            "p", cfg.p, "with bound=gaussian must be > 0.5 (Φ⁻¹(p) <= 0 admits more when less sure)"
        )
    for key in ("zeta", "lam"):
        if not (_finite(cfg[key]) and cfg[key] >= 0.0):
            raise ConfigError(key, cfg[key], "must be a finite number >= 0")
    if cfg.episodes < 1:
        raise ConfigError("episodes", cfg.episodes, "must be an integer >= 1")
    if cfg.horizon is not None and cfg.horizon < 1:
        raise ConfigError("horizon", cfg.horizon, "must be null or an integer >= 1")
    if cfg.seed < 0:
        raise ConfigError("seed", cfg.seed, "must be an integer >= 0")
    if not cfg.tracking.experiment.strip():
        raise ConfigError("tracking.experiment", repr(cfg.tracking.experiment), "must be a non-empty name")
    for group in BUILT:
        node = cfg.get(group)
        if node is None or "_target_" not in node:
            raise ConfigError(
                group, node, f"needs a config with _target_; allowed: {', '.join(group_options(group))}"
            )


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
    """Every interpolation resolves (to a value of its node's type); a task or optimiser reading geometry the
    system's YAML lacks is refused with every missing key named."""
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
        OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except MissingMandatoryValue as error:
        raise ConfigError(str(error.full_key), ..., "has no value (its YAML file must set it)") from None
    except OmegaConfBaseException as error:
        raise schema_error(error, {}) from None
