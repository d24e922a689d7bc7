"""The config schema, registered with Hydra's ConfigStore: Hydra and OmegaConf check every key and type of it.

`SafelearnConfig` types the primary config's knobs (``conf/config.yaml`` lists it first in its defaults), the
``tracking`` and ``paths`` groups and the choice of the concentration bound (`Bound`). A task's parameters are
typed by its own schema, declared beside the task (`experiments.tasks.params`) and registered here in the
``task_schema`` group under its task file's name: the primary config's defaults list places the chosen task's
schema under its values (``task_schema@task: ${task}``). Under, not over: merging a schema after the values
would resolve the task's list interpolations of the system's geometry there and then, and a later override of
the geometry would not reach the task. The constructor
nodes (env, model, explorer, optimizer) have no schema: a constructor's signature is theirs (the runner checks
every key against it, and the constructor its values).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore

from experiments.tasks.exp1 import EpisodicTask, Exp1Task
from experiments.tasks.params import TaskConfig
from experiments.tasks.rollout import RolloutTask
from experiments.tasks.safe_rl import ModelBasedTask, SafeRLTask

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
    artifacts: str = "mlartifacts"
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


# The schema of each task file (conf/task/<name>.yaml); a new task file needs its entry here.
TASK_SCHEMAS: dict[str, type[TaskConfig]] = {
    "rollout": RolloutTask,
    "exp1": Exp1Task,
    "exp1_episodic": EpisodicTask,
    "exp2": SafeRLTask,
    "exp3": ModelBasedTask,
}


def register_schema() -> None:
    """Register the schemas under the names the primary config's defaults list uses."""
    store = ConfigStore.instance()
    store.store(name="safelearn_schema", node=SafelearnConfig)
    for name, schema in TASK_SCHEMAS.items():
        store.store(group="task_schema", name=name, node=schema)
