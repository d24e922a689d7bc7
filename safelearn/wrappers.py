"""The safety filter for any agent: a gymnasium wrapper that puts the CBF-QP filter (3.17) in front of it.

``SafetyFilter(gymnasium.make("safelearn/Pendulum-v0"))`` replaces every action the agent sends by the filter's
projection onto the chance constraint (3.7) of the system's barrier set under the current matrix-variate GP,
followed by the backup rule (`safelearn.backup`) where the system has one, and learns the GP online:

- the system: ``env.unwrapped`` when it is a safelearn system (`ControlAffineEnv`), else the project's
  description of a gymnasium environment in `ADAPTERS` (gymnasium's MountainCarContinuous-v0 is the safelearn
  Mountain Car with Gym's semi-implicit update); the state x is ``env.unwrapped.state``;
- the GP starts from the system's safe seed data (`safelearn.data.seed_data` in the box of `DEFAULTS`, the same
  numbers as ``geometry.seed_data`` of its ``conf/env/<name>.yaml``; a system without an entry: its start box);
- schedule: every transition the wrapper sees (x, applied u, (x' − x)/dt, unless a state limit clipped it) is
  kept; every ``condition_every`` steps the GP is conditioned on all of them at its current hyperparameters, every
  ``refit_every`` steps its hyperparameters are retrained (a warm start), both under the data budget
  ``max_points`` kept by posterior variance (conf/model/mvgp.yaml's); a refit that fails keeps the last model;
- ``info`` gains ``proposed_action`` (what the agent sent), ``applied_action``, ``filter_status`` (unchanged /
  solved / fallback / failed; a backup override is a fallback) and ``c_value`` (c of (3.7) at the applied
  action, max over the barriers; < 0 is admitted), and ``backup`` (the backup rule overrode the action);
- `counts`: the repairs (solved), fallbacks (fallback or failed, backup overrides included), overrides, refits.

Fail safe as the filter: an action that cannot be repaired is replaced by the filter's least-unsafe action, a
model that cannot be evaluated by the action nearest zero; the environment always gets an action in its box.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import gymnasium
import numpy as np
import torch
from torch import Tensor

from safelearn.backup import BackupRule, Backups, Shield, ShieldResult
from safelearn.chance import ChanceConstraint
from safelearn.data import Transitions, seed_data
from safelearn.ecbf import authority_text, vanishing_control_term
from safelearn.envs.base import ControlAffineEnv
from safelearn.envs.mountain_car import MountainCarEnv
from safelearn.errors import ArgumentError
from safelearn.exploration.qp_filter import METHODS, STATUSES, QPFilter
from safelearn.models.mvgp import MatrixVariateGP

__all__ = [
    "ADAPTERS",
    "DEFAULTS",
    "STATUSES",
    "FilterCounts",
    "SafetyFilter",
    "SeedBox",
    "Shield",
    "system_of",
]


class SeedBox(NamedTuple):
    """Safe seed data: ``size`` transitions in segments of ``segment`` steps from starts uniform in [low, high],
    uniform actions held ``hold`` steps, safe states only (`safelearn.data.seed_data`)."""

    size: int
    low: tuple[float, ...]
    high: tuple[float, ...]
    segment: int = 20
    hold: int = 2


class SystemDefaults(NamedTuple):
    """What `SafetyFilter` uses for a system when not told otherwise: its seed data and its backup rule."""

    seed_data: SeedBox
    backup: BackupRule | None


# Per system (by `system_name`): the seed box of conf/env/<name>.yaml (geometry.seed_data, segment and hold of
# geometry.pairs; tests/test_wrappers.py checks they agree), and the backup rule (docs/reproduction.md):
# full torque (either way) checked 40 steps = 2 s ahead on the pendulum (25 steps are too few: a random agent then
# falls into the sector), full throttle either way 40 steps ahead on Mountain Car (or to its turning point), and on the
# cart-pole an LQR about three rest states of the track (Q of its conf/env policy) 60 steps = 1.2 s ahead, on the
# quadrotor an LQR to hover at the start (0, 1) or above the target (1, 0.6), R = 20 (R = 1 saturates into bang-bang
# differential thrust that lets it sink to the floor), 60 steps = 1.2 s ahead.
DEFAULTS: dict[str, SystemDefaults] = {
    "pendulum": SystemDefaults(SeedBox(80, (1.6, -0.5), (3.6, 0.5), 15, 3), BackupRule("extremes", 40)),
    "mountain_car": SystemDefaults(
        SeedBox(100, (-0.8, -0.01), (-0.45, 0.01), 40, 10), BackupRule("extremes", 40, turn=True)
    ),
    "cartpole": SystemDefaults(
        SeedBox(200, (-0.2, -1.0, -0.12, -1.0), (2.2, 1.0, 0.12, 1.0), 10, 2),
        BackupRule(
            "lqr",
            60,
            references=((-1.6, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), (1.6, 0.0, 0.0, 0.0)),
            lqr_q=(1.0, 1.0, 50.0, 1.0),
        ),
    ),
    "quadrotor2d": SystemDefaults(
        SeedBox(200, (-0.2, -1.0, 0.15, -1.0, -0.45, -3.0), (1.2, 1.0, 1.2, 1.0, 0.45, 3.0), 10, 2),
        BackupRule(
            "lqr",
            60,
            references=((0.0, 0.0, 1.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.6, 0.0, 0.0, 0.0)),
            lqr_q=(1.0, 1.0, 10.0, 1.0, 10.0, 1.0),
            lqr_r=20.0,
        ),
    ),
}

# gymnasium ids that are not safelearn systems, and the safelearn system each one is (tests check it step by step)
ADAPTERS: dict[str, Callable[[], ControlAffineEnv]] = {
    "MountainCarContinuous-v0": lambda: MountainCarEnv(integrator="semi_implicit"),
}


def system_of(env: gymnasium.Env) -> ControlAffineEnv:
    """The safelearn system behind a gymnasium environment: ``env.unwrapped`` itself, or its `ADAPTERS` entry."""
    if isinstance(env.unwrapped, ControlAffineEnv):
        return env.unwrapped
    spec = getattr(env.unwrapped, "spec", None) or getattr(env, "spec", None)
    name = getattr(spec, "id", None)
    if name not in ADAPTERS:
        raise ArgumentError(
            f"env={name or type(env.unwrapped).__name__}: SafetyFilter needs a safelearn system or one of "
            f"{sorted(ADAPTERS)}"
        )
    return ADAPTERS[name]()


@dataclass
class FilterCounts:
    """What the filter did since construction: steps, and per status; ``fallbacks`` counts every action the
    filter could not certify (fallback and failed, backup overrides included), ``backups`` the overrides."""

    steps: int = 0
    unchanged: int = 0
    repairs: int = 0
    fallbacks: int = 0
    failed: int = 0
    backups: int = 0
    refits: int = 0
    refit_failures: int = 0

    def record(self, result: ShieldResult) -> None:
        self.steps += 1
        self.unchanged += result.status == "unchanged"
        self.repairs += result.status == "solved"
        self.fallbacks += result.status in ("fallback", "failed")
        self.failed += result.status == "failed"
        self.backups += result.backup


def _count(name: str, value: Any, low: int, optional: bool = False) -> int | None:
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        allowed = f"an integer >= {low}" + (" or None" if optional else "")
        raise ArgumentError(f"{name}={value!r}: must be {allowed}")
    return int(value)


def _chain(env: gymnasium.Env) -> list[gymnasium.Env]:
    """env and every environment it wraps, outermost first."""
    chain = [env]
    while isinstance(chain[-1], gymnasium.Wrapper):
        chain.append(chain[-1].env)
    return chain


def _checked_seed_box(value: Any) -> SeedBox:
    """A `SeedBox` (or a mapping of its fields, `segment` and `hold` optional) with counts >= 1 and a finite box
    low <= high."""
    fields = SeedBox._fields
    if isinstance(value, Mapping):
        missing = [k for k in fields if k not in value and k not in SeedBox._field_defaults]
        unknown = [str(k) for k in value if k not in fields]
        if missing or unknown:
            wrong = ", ".join([f"missing {missing}"] * bool(missing) + [f"unknown {unknown}"] * bool(unknown))
            raise ArgumentError(f"seed_data={dict(value)!r}: {wrong}; the fields are {fields}")
        value = SeedBox(**value)
    if not isinstance(value, SeedBox):
        raise ArgumentError(
            f"seed_data={value!r}: must be a SeedBox, a mapping of its fields {fields} or None"
        )
    size, segment, hold = (
        _count(f"seed_data.{k}", getattr(value, k), 1) for k in ("size", "segment", "hold")
    )
    try:
        low, high = (np.asarray(v, dtype=np.float64) for v in (value.low, value.high))
    except (TypeError, ValueError):
        low = high = np.array([math.nan])
    if not (low.ndim == 1 and low.shape == high.shape and np.isfinite(low).all() and np.isfinite(high).all()):
        raise ArgumentError(
            f"seed_data low/high={value.low!r}, {value.high!r}: must be finite lists of n numbers"
        )
    if not (low <= high).all():
        raise ArgumentError(f"seed_data low/high={value.low!r}, {value.high!r}: must have low <= high")
    return SeedBox(size, tuple(low.tolist()), tuple(high.tolist()), segment, hold)


class SafetyFilter(gymnasium.Wrapper, gymnasium.utils.RecordConstructorArgs):
    """The CBF-QP safety filter (3.17) of a learned GP, with the backup rule, in front of any agent (module).

    Args:
        env: a safelearn system (``gymnasium.make("safelearn/...")``) or an environment of `ADAPTERS`.
        p, zeta, bound: the chance constraint (3.7) (the experiments' defaults p = 0.95, ζ = 0.1, Cantelli).
        method: the QP solver, "auto" | "closed_form" | "clarabel" (`QPFilter`).
        margin: the slack of the filter's constraint, c <= −margin.
        k_alpha: the filter's ECBF gains (as `BarrierSet.with_gains`); None: the system's own.
        seed_data: where the seed data are gathered (a `SeedBox` or a mapping of its fields); None: the
            system's `DEFAULTS` (else its start box: 100 transitions, segments of 20 steps, actions held 2).
        backup: the backup rule (a `BackupRule` or a mapping of its fields); "auto": the system's `DEFAULTS`
            (none for a system without an entry); None: the filter alone.
        condition_every, refit_every: the GP is conditioned on every transition seen so far every
            ``condition_every`` steps and retrained every ``refit_every`` steps (None: never).
        max_points: the GP's data budget (kept by posterior variance).
        seed: the seed of the seed data.

    Attributes:
        system: the safelearn system (its barriers, box, integrator).
        model: the GP; shield: the filter and the backups; counts: `FilterCounts`; data: every transition kept.
    """

    def __init__(self, env: gymnasium.Env, **kwargs: Any) -> None:
        if any(isinstance(e, SafetyFilter) for e in _chain(env)):
            raise ArgumentError("env is already behind a SafetyFilter: one filter, one GP")
        gymnasium.utils.RecordConstructorArgs.__init__(self, **kwargs)  # env.spec recreates it (check_env)
        gymnasium.Wrapper.__init__(self, env)
        settings = self.check_arguments(**kwargs)
        self.system = system = system_of(env)
        self.condition_every, self.refit_every = settings["condition_every"], settings["refit_every"]
        self.seed = settings["seed"]
        defaults = DEFAULTS.get(getattr(system, "system_name", ""))
        box = settings["seed_data"] or self._seed_box(defaults)
        if len(box.low) != system.n:
            raise ArgumentError(
                f"seed_data low/high={box.low!r}, {box.high!r}: must hold n={system.n} numbers"
            )
        rule = settings["backup"]
        if rule == "auto":
            rule = defaults.backup if defaults is not None else None
        self.model = MatrixVariateGP(system.n, system.m, max_points=settings["max_points"])
        gains = settings["k_alpha"]
        barriers = system.barriers if gains is None else system.barriers.with_gains(gains)
        low, high = system.action_low, system.action_high
        qp = QPFilter(
            self.model,
            barriers,
            low,
            high,
            settings["constraint"],
            margin=settings["margin"],
            method=settings["method"],
        )
        self.data = seed_data_of(system, box, self.seed)
        self.model.fit(*self.data)
        self.shield = Shield(qp, Backups(system, self.model, rule) if rule is not None else None)
        self._warn_if_never_viable()
        self._warn_if_no_authority()
        self.counts = FilterCounts()
        self._pending: list[Tensor] = []  # (1, n + m + n) rows of the transitions since the last update

    @staticmethod
    def check_arguments(
        *,
        p: float = 0.95,
        zeta: float = 0.1,
        bound: str = "cantelli",
        method: str = "auto",
        margin: float = 1e-6,
        k_alpha: Any = None,
        seed_data: SeedBox | Mapping[str, Any] | None = None,
        backup: BackupRule | Mapping[str, Any] | str | None = "auto",
        condition_every: int | None = 50,
        refit_every: int | None = 500,
        max_points: int | None = 500,
        seed: int = 0,
    ) -> dict[str, Any]:
        """The keyword arguments of `SafetyFilter` (class docstring), checked: an `ArgumentError` (one line) for
        a bad value, a TypeError for an unknown name; returns them normalised (``constraint`` for p, ζ, bound)."""
        if method not in METHODS:
            raise ArgumentError(f"method={method!r}: must be one of {METHODS}")
        if isinstance(margin, bool) or not (isinstance(margin, int | float) and 0 <= margin < math.inf):
            raise ArgumentError(f"margin={margin!r}: must be a finite number >= 0")
        seed_data = None if seed_data is None else _checked_seed_box(seed_data)
        if isinstance(backup, Mapping):
            backup = BackupRule(**backup)
        if not (backup is None or backup == "auto" or isinstance(backup, BackupRule)):
            raise ArgumentError(
                f"backup={backup!r}: must be 'auto', None, a BackupRule or a mapping of its fields"
            )
        return {
            "constraint": ChanceConstraint(p, zeta, bound),
            "method": method,
            "margin": float(margin),
            "k_alpha": k_alpha,
            "seed_data": seed_data,
            "backup": backup,
            "condition_every": _count("condition_every", condition_every, 1, optional=True),
            "refit_every": _count("refit_every", refit_every, 1, optional=True),
            "max_points": _count("max_points", max_points, 1, optional=True),
            "seed": _count("seed", seed, 0),
        }

    def _warn_if_no_authority(self) -> None:
        """Warn where a barrier's control term vanishes in the start box (`vanishing_control_term`, on a grid of
        5 values per coordinate, 3 above n = 4): no action repairs that barrier's condition there."""
        system = self.system
        grid = system.start_grid([5 if system.n <= 4 else 3] * system.n)
        for name, barrier in zip(system.barriers.names, system.barriers, strict=True):
            if (found := vanishing_control_term(barrier, system.drift, system.gain, grid)) is not None:
                warnings.warn(
                    f"SafetyFilter: the control term L_g L_f^(r-1) h of barrier {name!r} of "
                    f"{type(system).__name__} vanishes in its start box ({authority_text(found)}): no action "
                    "repairs that barrier's condition there, so the filter falls back where it is broken",
                    stacklevel=3,
                )

    def _warn_if_never_viable(self) -> None:
        """Warn when no backup is viable from any seed state: the rule would then override every action."""
        backups = self.shield.backups
        if backups is None or bool(backups.check(self.data[0]).viable.any()):
            return
        warnings.warn(
            f"SafetyFilter: no backup of the rule {backups.rule.kind!r} (horizon {backups.rule.horizon}) keeps "
            f"{type(self.system).__name__} safe from any of its {len(self.data[0])} seed states on the GP's mean: "
            "every action would be overridden; pass another backup= (or backup=None for the filter alone)",
            stacklevel=3,
        )

    def _seed_box(self, defaults: SystemDefaults | None) -> SeedBox:
        if defaults is not None:
            return defaults.seed_data
        low, high = self.system.start_low, self.system.start_high
        return SeedBox(100, tuple(map(float, low)), tuple(map(float, high)))

    def _state(self) -> Tensor:
        state = self.env.unwrapped.state
        if state is None:
            raise RuntimeError("call reset() before step()")
        return torch.as_tensor(np.asarray(state, dtype=np.float64)).reshape(self.system.n)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        if self.shield.backups is not None:
            self.shield.backups.last = None  # a new trajectory follows no plan yet
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Filter the agent's action, apply it, learn from the transition; ``info`` says what happened."""
        proposed = np.array(action, dtype=np.float64).reshape(-1)
        if proposed.size != self.system.m:
            raise ArgumentError(f"action={action!r}: must hold {self.system.m} values")
        x = self._state()
        u_ref = torch.as_tensor(np.clip(proposed, self.system.action_low, self.system.action_high))
        result = self.shield.filter(x, u_ref)
        applied = result.u.numpy().copy()
        obs, reward, terminated, truncated, info = self.env.step(applied.astype(self.env.action_space.dtype))
        self.counts.record(result)
        self._learn(x, result.u, self._state())
        info = {
            **info,
            "proposed_action": proposed,
            "applied_action": applied,
            "filter_status": result.status,
            "c_value": result.c_value,
            "backup": result.backup,
        }
        return obs, reward, terminated, truncated, info

    def _learn(self, x: Tensor, u: Tensor, x_next: Tensor) -> None:
        """Keep the transition (unless a state limit clipped it) and update the GP on the schedule."""
        system = self.system
        if not bool(system.transition(x[None], u[None].to(x)).clipped[0]):
            self._pending.append(torch.cat([x, u.to(x), (x_next - x) / system.dt])[None])
        steps = self.counts.steps
        refit = self.refit_every is not None and steps % self.refit_every == 0
        condition = self.condition_every is not None and steps % self.condition_every == 0
        if not (refit or condition) or not self._pending:
            return
        rows = torch.cat(self._pending)
        n, m = system.n, system.m
        self.data = self.data + Transitions(rows[:, :n], rows[:, n : n + m], rows[:, n + m :])
        self._pending = []
        try:
            if refit:
                self.model.fit(*self.data)
                self.counts.refits += 1
            else:
                self.model.condition(*self.data)
        except torch.linalg.LinAlgError:
            self.counts.refit_failures += 1  # the model stays as it was
        if self.shield.backups is not None:
            self.shield.backups.refresh()


def seed_data_of(system: ControlAffineEnv, box: SeedBox, seed: int) -> Transitions:
    """The safe seed data of ``box`` on the system (`safelearn.data.seed_data`)."""
    return seed_data(system, box.size, box.low, box.high, box.segment, box.hold, seed)
