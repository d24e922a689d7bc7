"""Checks of a task's keys against the built system, run before any MLflow run exists.

The task's schema (`experiments.tasks.params`) has checked the types at composition; what a type cannot say is
checked here: ranges, sizes, boxes inside the safe set and the ECBF invariant set. A task config may name a
``check(params, ctx)`` function (see `experiments.app.runner`); it uses these helpers, each raising `ConfigError`
with the key (``task.<key>``), the value and what is allowed, so that a bad value stops with one line and exit
code 2, like every other key.
"""

from __future__ import annotations

import itertools
import warnings
from typing import Any

import numpy as np
import torch

from experiments.errors import ConfigError
from safelearn.barriers import Barrier
from safelearn.ecbf import authority_text, ecbf_invariant, vanishing_control_term
from safelearn.envs.base import ControlAffineEnv


def integer(params: dict[str, Any], key: str, low: int = 1, optional: bool = False) -> None:
    """``params[key]`` is an int >= low (or None when optional)."""
    value = params[key]
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        allowed = f"must be {'null or ' if optional else ''}an integer >= {low}"
        raise ConfigError(f"task.{key}", value, allowed)


def number(params: dict[str, Any], key: str, low: float = 0.0, high: float = float("inf")) -> None:
    """``params[key]`` is a finite number in [low, high]."""
    value = params[key]
    ok = isinstance(value, int | float) and not isinstance(value, bool) and np.isfinite(value)
    if not (ok and low <= value <= high):
        raise ConfigError(f"task.{key}", value, f"must be a finite number in [{low:g}, {high:g}]")


MEMORY_LIMIT = 4 * 2**30  # bytes: a grid or buffer a run would allocate beyond this is refused up front


def memory(key: str, value: Any, nbytes: float, what: str) -> None:
    """Refuse ``key=value`` with one line when it makes a run allocate ``nbytes`` > MEMORY_LIMIT for ``what``
    (found out before any work, not by an out-of-memory kill)."""
    if nbytes > MEMORY_LIMIT:
        raise ConfigError(
            key,
            value,
            f"{what} would need {nbytes / 2**30:.1f} GiB (limit {MEMORY_LIMIT / 2**30:.0f} GiB): use fewer points",
        )


def box(params: dict[str, Any], low_key: str, high_key: str, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Two finite lists of ``size`` numbers with low <= high."""
    try:
        low = np.asarray(params[low_key], dtype=np.float64)
        high = np.asarray(params[high_key], dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"task.{low_key}", params[low_key], f"must be a list of {size} numbers") from None
    for key, value in ((low_key, low), (high_key, high)):
        if value.shape != (size,) or not np.all(np.isfinite(value)):
            raise ConfigError(f"task.{key}", params[key], f"must be a list of {size} finite numbers")
    if np.any(low > high):
        raise ConfigError(
            f"task.{low_key}", params[low_key], f"must be <= task.{high_key}={params[high_key]}"
        )
    return low, high


def box_grid(low: np.ndarray, high: np.ndarray, per_dim: int | None = None) -> torch.Tensor:
    """A regular grid over the box, corners and centre included: (per_dim**n, n) float64; per_dim 9 for n <= 4,
    5 above (15,625 points at n = 6)."""
    per_dim = (9 if len(low) <= 4 else 5) if per_dim is None else per_dim
    axes = [np.linspace(lo, hi, per_dim) for lo, hi in zip(low, high, strict=True)]
    return torch.as_tensor(np.array(list(itertools.product(*axes))), dtype=torch.float64)


def safe_box(env: ControlAffineEnv, params: dict[str, Any], low_key: str, high_key: str) -> None:
    """Every point of a grid over the box [low, high] is safe, h ≥ 0 (a safely gathered data set needs it)."""
    low, high = box(params, low_key, high_key, env.n)
    grid = box_grid(low, high)
    unsafe = ~env.is_safe(grid)
    if bool(unsafe.any()):
        x = grid[unsafe][0].tolist()
        raise ConfigError(
            f"task.{low_key}/{high_key}",
            f"[{params[low_key]}, {params[high_key]}]",
            f"the box must lie in the safe set h >= 0 of {type(env).__name__}; it holds the unsafe state {x}",
        )


def warn_or_refuse(params: dict[str, Any], key: str, message: str) -> None:
    """Raise `ConfigError` on ``task.<key>`` when it is "refuse", else warn (``task.<key>=warn`` overrides)."""
    if params[key] == "refuse":
        raise ConfigError(f"task.{key}", params[key], f"{message} (set task.{key}=warn to run anyway)")
    warnings.warn(message, stacklevel=2)


def invariant_box(
    env: ControlAffineEnv, params: dict[str, Any], low_key: str, high_key: str, key: str
) -> None:
    """Exploration starts inside the invariant set of the exponential CBF (the set from which CBC⁽ʳ⁾ ≥ 0 keeps
    the system safe); refuse, or warn with ``task.<key>=warn``."""
    low, high = box(params, low_key, high_key, env.n)
    grid = box_grid(low, high)
    for name, barrier in zip(env.barriers.names, env.barriers, strict=True):
        inside = ecbf_invariant(barrier, env.drift, grid).inside
        if not bool(inside.all()):
            x = grid[~inside][0].tolist()
            warn_or_refuse(
                params,
                key,
                f"task.{low_key}/{high_key}: exploration would start outside the ECBF invariant set of barrier "
                f"{name!r} of {type(env).__name__} (e.g. at {x}), where the CBF guarantee does not hold",
            )
        control_authority(env, name, barrier, grid, f"task.{low_key}/{high_key}")


def control_authority(
    env: ControlAffineEnv, name: str, barrier: Barrier, grid: torch.Tensor, where: str
) -> None:
    """Warn where a barrier's control term L_g L_f^{r-1} h vanishes on the grid, or between its points
    (`safelearn.ecbf.vanishing_control_term`): there the filter has no authority over that barrier's condition."""
    found = vanishing_control_term(barrier, env.drift, env.gain, grid)
    if found is not None:
        warnings.warn(
            f"{where}: the control term L_g L_f^(r-1) h of barrier {name!r} of {type(env).__name__} vanishes in "
            f"the box ({authority_text(found)}): no action can repair the barrier's condition where it does "
            "(choose a barrier whose control term keeps its sign over the box, e.g. two half-spaces for a "
            "quadratic one, or a box clear of where it vanishes)",
            stacklevel=2,
        )
