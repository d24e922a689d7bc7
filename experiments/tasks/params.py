"""What every task config holds, and the choices of the task keys, as the types of the task schemas.

Each task kind declares its parameters as a dataclass beside its function (`experiments.tasks.exp1.Exp1Task`,
`experiments.tasks.safe_rl.SafeRLTask`, ...); the application registers them with Hydra's ConfigStore and places
the chosen task's schema under its YAML values (`experiments.app.schema`), so Hydra and OmegaConf refuse a key the
task does not have and a value of the wrong type (an enum member for a choice) at composition. A schema holds
types, not values (its parameters are MISSING: the YAML files hold them). What a type cannot say (ranges, sizes,
boxes inside the safe set) the task's ``check`` function checks against the built system.

The enums' values are the library's own choices (`safelearn.loop.ON_INFEASIBLE`, ...; a test keeps them equal);
each member's name is its value, so the YAML, the MLflow params and the resolved config all read ``skip``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from omegaconf import MISSING


@dataclass
class TaskConfig:
    """The keys every task config has besides its parameters: its ``name`` (the MLflow experiment), the task
    function (``_target_``, a partial), and the dotted paths of its ``assemble`` (sweep -> tables) and ``check``
    (keys against the built system) functions and the metric a sweep optimises (``objective``), each null where
    the task has none."""

    name: str = MISSING
    _target_: str = MISSING
    _partial_: bool = MISSING
    assemble: str | None = None
    check: str | None = None
    objective: str | None = None


class OnInfeasible(StrEnum):
    """Algorithm 4 when the QP has no admissible action: skip it (fail safe) or apply the fallback (line 16)."""

    skip = "skip"
    apply = "apply"


class StartCheck(StrEnum):
    """An exploration box outside the ECBF invariant set: refuse the run, or warn and run anyway."""

    refuse = "refuse"
    warn = "warn"


class Source(StrEnum):
    """The policy optimiser's experience in the Algorithm-3 loop: the true system (Experiment 2) or the model."""

    true_system = "true_system"
    model = "model"


class Shield(StrEnum):
    """The policy's actions as learned (the thesis) or passed through the CBF-QP filter (3.17)."""

    none = "none"
    qp_filter = "qp_filter"


class RolloutMode(StrEnum):
    """A model rollout steps the posterior mean of F or a matrix-normal draw per state and step."""

    mean = "mean"
    sample = "sample"


class RolloutStarts(StrEnum):
    """Model rollouts start from the initial-state distribution (the thesis) or from visited true states."""

    initial = "initial"
    branch = "branch"
