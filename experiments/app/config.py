"""The command line as configs: every job a command line describes is composed and validated before Hydra
launches anything, so ``python run.py p=1.5`` or a sweep with one bad value exits non-zero with one line and
creates no MLflow run.

The jobs are what Hydra's basic sweeper would launch: the product of every swept override's values, read with
Hydra's own override parser. Each is composed with Hydra's compose API against the schema
(`experiments.app.schema`) and checked (`experiments.app.validation`). Also here: the overrides of a multirun with
the experiment file's sweep (`sweep_overrides`), Hydra's output directory of a command line, and the names of
runs and sweeps written from their command lines.
"""

from __future__ import annotations

import itertools
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import yaml
from hydra import compose, initialize_config_dir
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import Override
from hydra.core.utils import setup_globals
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from experiments.app.schema import CONF_DIR, register_schema
from experiments.app.validation import composition_error, validate
from experiments.errors import ConfigError


def _parse(overrides: Sequence[str]) -> list[Override]:
    try:
        return OverridesParser.create().parse_overrides(list(overrides))
    except HydraException as error:
        raise composition_error(error, {}) from None


def _values(override: Override) -> list[str]:
    """The override as written, or one ``key=value`` per value of a sweep (``zeta=0.1,1``, ``seed=range(3)``)."""
    if not override.is_sweep_override():
        return [override.input_line]
    return [f"{override.get_key_element()}={v}" for v in override.sweep_string_iterator()]


def jobs(overrides: Sequence[str]) -> list[list[str]]:
    """The overrides of every job of the command line (one for a single run), the first with every sweep at
    its first value; Hydra's settings (``hydra…``) are left out."""
    user = [o for o in _parse(overrides) if not o.key_or_group.startswith("hydra")]
    return [list(job) for job in itertools.product(*(_values(o) for o in user))]


def _given(job: Sequence[str]) -> dict[str, str]:
    """Each overridden key and its value as written (the error messages show the user's text)."""
    return {o.key_or_group: o.get_value_element_as_str() for o in _parse(job) if not o.is_delete()}


def _compose(job: list[str], hydra: bool = False) -> DictConfig:
    try:
        return compose(config_name="config", overrides=job, return_hydra_config=hydra)
    except (HydraException, OmegaConfBaseException) as error:
        raise composition_error(error, _given(job)) from None
    except yaml.YAMLError as error:
        raise _yaml_error(error) from None


def _yaml_error(error: yaml.YAMLError) -> ConfigError:
    """A config file that is not YAML, as one line: the file, the line and column, and what the parser met."""
    mark = getattr(error, "problem_mark", None)
    where = (
        f"{mark.name}, line {mark.line + 1}, column {mark.column + 1}"
        if mark is not None
        else "a config file"
    )
    problem = ": ".join(
        str(p) for p in (getattr(error, "context", None), getattr(error, "problem", None)) if p
    )
    return ConfigError(where, ..., f"not valid YAML ({problem or error})")


def check_command_line(overrides: list[str], typed: bool = True) -> list[DictConfig]:
    """Compose and validate the config of every job of the command line (for a multirun, pass
    `sweep_overrides`); ``typed=False`` without the task schemas (`register_schema`): the knobs, the keys, the
    groups and the interpolations, before torch is imported.

    Returns:
        The composed configs, the first one with every sweep at its first value.

    Raises:
        ConfigError: naming the offending key and value, before anything runs.
    """
    register_schema(typed)
    composed = []
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        for job in jobs(overrides):
            cfg = _compose(job)
            validate(cfg)
            composed.append(cfg)
    return composed


def _compose_with_hydra(overrides: list[str]) -> DictConfig:
    """The config of the first job with its ``hydra`` node (the task's schema is not needed for it)."""
    register_schema(typed=False)
    setup_globals()  # the ${now:...} resolver of the output directories
    first = [o.input_line if not o.is_sweep_override() else _values(o)[0] for o in _parse(overrides)]
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return _compose(first, hydra=True)


def sweep_overrides(overrides: list[str]) -> list[str]:
    """The overrides of a multirun: the command line plus the experiment file's ``hydra.sweeper.params`` for
    keys the command line does not set (Hydra merges them the same way)."""
    node = _compose_with_hydra(overrides).hydra.sweeper.get("params")
    params = OmegaConf.to_container(node) if node is not None else {}
    given = {o.key_or_group for o in _parse(overrides)}
    return overrides + [f"{k}={v}" for k, v in params.items() if k not in given]


def output_dir(overrides: list[str], multirun: bool) -> tuple[str, Path]:
    """The Hydra output directory of the command line, as (key, path): ``hydra.sweep.dir`` for a multirun, else
    ``hydra.run.dir``."""
    key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
    return key, Path(str(OmegaConf.select(_compose_with_hydra(overrides), key)))


def experiment_file(overrides: Sequence[str]) -> str | None:
    """The experiment file of a command line (``+experiment=exp2_shield`` -> ``exp2_shield``), if any."""
    chosen = [o.get_value_element_as_str() for o in _parse(overrides) if o.key_or_group == "experiment"]
    return chosen[-1] if chosen else None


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
    return [o.key_or_group for o in _parse(overrides) if o.is_sweep_override()]


def to_container(cfg: DictConfig) -> dict[str, Any]:
    """The resolved config as plain dicts and lists."""
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
