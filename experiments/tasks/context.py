"""What a task is given: the built objects of its run (`Context`) and a tracker to record into (`Recorder`).

A task is a function ``task(ctx, tracker, **params) -> metrics`` (its params are its config keys); its
``assemble`` function turns a finished sweep's child runs into the parent's tables. Tasks never read the config
object, and they record through the `Recorder` interface, which the application's MLflow tracker and the
in-memory tracker of the tests both provide.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from safelearn.agents.optimizers.base import PolicyOptimizer
from safelearn.chance import ChanceConstraint
from safelearn.envs.base import ControlAffineEnv
from safelearn.exploration.base import Explorer
from safelearn.models.base import DynamicsModel
from safelearn.seeding import Streams


@dataclass
class Context:
    """Everything a task needs, built from the config in dependency order by the application's runner: the
    system, the dynamics belief, the explorer, the policy optimiser (None for exploration only), the run's
    chance constraint (3.7) (p, ζ and the bound), its random streams, and the thesis knobs that are not objects;
    ``config`` is the resolved config as plain data (for titles and the figures' axes)."""

    env: ControlAffineEnv
    model: DynamicsModel
    explorer: Explorer
    optimizer: PolicyOptimizer | None
    constraint: ChanceConstraint
    streams: Streams
    seed: int
    lam: float
    episodes: int
    horizon: int
    config: dict[str, Any]


class Recorder(Protocol):
    """Where a task records a run: metrics (MLflow step = iteration), text, figures and bytes as artifacts, and
    the text artifacts of other runs of the same store (a sweep's children, for its tables)."""

    def log_metrics(self, metrics: Mapping[str, float], step: int = 0) -> None: ...

    def log_text(self, text: str, artifact_file: str) -> None: ...

    def log_figure(self, figure: Any, artifact_file: str) -> None: ...

    def log_bytes(self, data: bytes, artifact_file: str) -> None: ...

    def read_text(self, run_id: str, artifact_file: str) -> str: ...


def fit_metrics(model: DynamicsModel) -> dict[str, float]:
    """What the model is conditioned on (``model/num_points``, ``model/num_dropped`` by its data budget) and
    ``model/fit_failed``, ``model/stopped_early``, ``model/converged``, ``model/fit_iterations`` and
    ``model/fit_seconds`` of its last fit (``fit_info``; none for the oracle)."""
    out = {"model/num_points": float(model.num_points), "model/num_dropped": float(model.num_dropped)}
    info = getattr(model, "fit_info", None)
    if info is not None:
        out["model/fit_failed"] = float(info.failed)
        out["model/stopped_early"] = float(info.stopped_early)
        out["model/converged"] = float(info.converged)
        out["model/fit_iterations"] = float(info.iterations)
        out["model/fit_seconds"] = float(info.seconds)
    return out
