"""The system registry: a system registers itself, and importing `safelearn.envs` registers every system.

A system is a plug-in (DESIGN §1): one module in `safelearn/envs/` whose `ControlAffineEnv` subclass is
decorated with `register_system`. `safelearn.envs` imports every module of its package (`import_submodules`),
so the decorator runs, the class enters `SYSTEMS` (name -> class) and gymnasium's registry (entry point
"module:Class", so the spec stays serialisable), and no other file changes. A module that fails to import is
skipped with a warning naming it, its file and line and its error (`SkippedModuleWarning`).
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import pkgutil
import traceback
import warnings
from collections.abc import Callable
from typing import TypeVar

import gymnasium
from gymnasium.envs.registration import parse_env_id

from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError

__all__ = ["SYSTEMS", "SkippedModuleWarning", "import_submodules", "register_system", "unregister_system"]

SystemT = TypeVar("SystemT", bound=type[ControlAffineEnv])

SYSTEMS: dict[str, type[ControlAffineEnv]] = {}  # name -> class, in import order


def _entry_point(cls: type) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def register_system(name: str, *, gym_id: str, max_episode_steps: int) -> Callable[[SystemT], SystemT]:
    """Class decorator: add a ControlAffineEnv subclass to `SYSTEMS` under name and register it with gymnasium.

    Sets the class attributes `system_name`, `gym_id` and `max_episode_steps`. Registering the same class
    (same module and qualified name, e.g. after a module reload) again replaces the entry silently.

    Args:
        name: registry key, a Python identifier (the conf/env file name by convention).
        gym_id: gymnasium id, "[namespace/]Name-vN".
        max_episode_steps: the episode limit gymnasium's TimeLimit applies (> 0).

    Raises:
        ArgumentError: bad arguments, an abstract or non-module-level class, or a name or id already taken by
            another class.
    """
    if not (isinstance(name, str) and name.isidentifier()):
        raise ArgumentError(f"name must be a Python identifier such as 'mountain_car', got {name!r}")
    try:
        parse_env_id(gym_id)
    except (gymnasium.error.Error, TypeError) as err:
        raise ArgumentError(
            f"gym_id must be a gymnasium id '[namespace/]Name-vN', got {gym_id!r}: {err}"
        ) from None
    if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, int) or max_episode_steps < 1:
        raise ArgumentError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")

    def decorate(cls: SystemT) -> SystemT:
        if not (inspect.isclass(cls) and issubclass(cls, ControlAffineEnv)) or inspect.isabstract(cls):
            raise ArgumentError(f"register_system needs a concrete ControlAffineEnv subclass, got {cls!r}")
        entry = _entry_point(cls)
        if "<locals>" in cls.__qualname__:
            raise ArgumentError(f"{entry} must be defined at module level (gymnasium imports it by name)")
        for other_name, other in SYSTEMS.items():
            if (other_name == name) != (_entry_point(other) == entry):
                raise ArgumentError(
                    f"cannot register {entry} as {name!r}: {_entry_point(other)} is registered as {other_name!r}"
                )
        spec = gymnasium.registry.get(gym_id)
        if spec is not None and spec.entry_point != entry:
            raise ArgumentError(
                f"gym_id {gym_id!r} is already registered to {spec.entry_point!r}, not {entry!r}"
            )
        # a re-registration (same class) replaces the spec without gymnasium's "Overriding" warning
        gymnasium.registry.pop(gym_id, None)
        gymnasium.register(id=gym_id, entry_point=entry, max_episode_steps=max_episode_steps)
        cls.system_name = name
        cls.gym_id = gym_id
        cls.max_episode_steps = max_episode_steps
        SYSTEMS[name] = cls
        return cls

    return decorate


def unregister_system(name: str) -> type[ControlAffineEnv]:
    """Remove a system from `SYSTEMS` and its id from gymnasium's registry; returns its class."""
    if name not in SYSTEMS:
        raise ArgumentError(f"no system named {name!r}; registered: {sorted(SYSTEMS)}")
    cls = SYSTEMS.pop(name)
    gymnasium.registry.pop(cls.gym_id, None)
    return cls


class SkippedModuleWarning(UserWarning):
    """A module of a systems package failed to import and was skipped (`import_submodules`)."""


def import_submodules(package: str) -> list[str]:
    """Import every module of a package (one level), so that their `register_system` decorators run.

    A module that fails to import (a new system with a typo or a refused registration) is skipped with a
    `SkippedModuleWarning` naming the module, its file and its error: the other systems stay usable, as gymnasium
    does with a plug-in that fails to load, and a config naming the skipped system is refused with the same error.

    Returns the imported module names, in file-name order (the skipped ones left out).
    """
    path = importlib.import_module(package).__path__
    names = [info.name for info in pkgutil.iter_modules(path, prefix=f"{package}.")]
    imported = []
    for module_name in names:
        try:
            importlib.import_module(module_name)
        except Exception as error:  # any error of a plug-in's own code
            warnings.warn(
                f"skipped {module_name} ({_where(module_name, error)}): it failed to import, so its systems are "
                f"not registered: {type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}",
                SkippedModuleWarning,
                stacklevel=2,
            )
            continue
        imported.append(module_name)
    return imported


def _where(module_name: str, error: BaseException) -> str:
    """The module's file and the line of it where ``error`` was raised (``path/slope.py:12``)."""
    spec = importlib.util.find_spec(module_name)
    origin = spec.origin if spec is not None and spec.origin else module_name
    lines = [t.lineno for t in traceback.extract_tb(error.__traceback__) if t.filename == origin]
    if (
        isinstance(error, SyntaxError) and error.filename == origin
    ):  # raised compiling it: no frame of its own
        lines.append(error.lineno)
    return f"{origin}:{lines[-1]}" if lines else origin
