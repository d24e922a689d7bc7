"""The config schema, registered with Hydra's ConfigStore: Hydra and OmegaConf check every key and type of it.

`SafelearnConfig` types the primary config's knobs (``conf/config.yaml`` lists it first in its defaults), the
``tracking`` and ``paths`` groups and the choice of the concentration bound (`Bound`). A task's parameters are
typed by its own schema, declared beside the task (`experiments.tasks.params`) and registered here in the
``task_schema`` group under its task file's name: the primary config's defaults list places the chosen task's
schema under its values (``task_schema@task: ${task}``). Under, not over: merging a schema after the values
would resolve the task's list interpolations of the system's geometry there and then, and a later override of
the geometry would not reach the task. The constructor
nodes (env, model, explorer, optimizer) have no schema: a constructor's signature is theirs (the runner checks
every key against it, and the constructor its values). This module imports no task module (they import torch):
run.py checks the knobs of a command line against the schema without the task schemas first (`register_schema`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from hydra.utils import get_class

from experiments.tasks.params import TaskConfig

CONF_DIR = (
    Path(__file__).resolve().parents[2] / "conf"
)  # the composition root: conf/config.yaml and its groups


def group_options(group: str) -> list[str]:
    """The config names available in a group folder of conf/."""
    return sorted(p.stem for p in (CONF_DIR / group).glob("*.yaml"))


class Bound(StrEnum):
    """The concentration bound of (3.6) (`safelearn.safety.BOUNDS`): Cantelli (the thesis) or the Gaussian."""

    cantelli = "cantelli"
    gaussian = "gaussian"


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
    artifacts: str | None = None  # None: mlartifacts/ beside the sqlite database (experiments.app.store)
    results: str = "results"
    outputs: str = "outputs"
    multirun: str = "multirun"


@dataclass
class SafelearnConfig:
    """Top-level schema; the group nodes env, model, explorer, optimizer are constructor configs, the task node
    is typed by its task's schema."""

    seed: int = 0
    p: float = 0.95
    zeta: float = 0.1
    lam: float = 0.0
    episodes: int = 2
    horizon: int | None = None
    bound: Bound = Bound.cantelli
    env: Any = None
    model: Any = None
    explorer: Any = None
    optimizer: Any = None
    task: Any = None
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    paths: PathsConfig = field(default_factory=PathsConfig)


# The schema of each task file (conf/task/<name>.yaml), by where it is declared (beside its task, whose module
# imports torch: `task_schema` imports it when asked); a new task file needs its entry here.
TASK_SCHEMAS: dict[str, str] = {
    "rollout": "experiments.tasks.rollout.RolloutTask",
    "exp1": "experiments.tasks.exp1.Exp1Task",
    "exp1_episodic": "experiments.tasks.exp1.EpisodicTask",
    "exp2": "experiments.tasks.safe_rl.SafeRLTask",
    "exp3": "experiments.tasks.safe_rl.ModelBasedTask",
}


def task_schema(name: str) -> type[TaskConfig]:
    """The schema dataclass of task file ``name`` (importing its task module)."""
    return get_class(TASK_SCHEMAS[name])


def register_schema(typed: bool = True) -> None:
    """Register the schemas under the names the primary config's defaults list uses.

    ``typed=False`` is the check of a command line before torch loads (run.py): the top level, ``tracking`` and
    ``paths`` are typed, a task node is its YAML's values, untyped, until the typed schemas are registered; it
    never replaces a typed schema registered before."""
    store = ConfigStore.instance()
    store.store(name="safelearn_schema", node=SafelearnConfig)
    try:
        registered = set(store.list("task_schema"))
    except OSError:  # none yet
        registered = set()
    for name in TASK_SCHEMAS:
        if typed:
            store.store(group="task_schema", name=name, node=task_schema(name))
        elif f"{name}.yaml" not in registered:
            store.store(group="task_schema", name=name, node={})
