"""The system registry: register_system, unregister_system, discovery of the package's modules."""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys
import textwrap
import warnings
from collections.abc import Iterator
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import safelearn.envs
from safelearn.envs import SYSTEMS, ControlAffineEnv, MountainCarEnv, PendulumEnv, register_system
from safelearn.envs.registry import SkippedModuleWarning, import_submodules, unregister_system

from .contract import CONTRACT

PLUGIN = '''
"""A one-dimensional system ẋ = u with the wall x <= 1 (relative degree 1), registered by its own module."""

import numpy as np
import torch

from safelearn.barriers import HalfSpaceBarrier
from safelearn.envs import ControlAffineEnv, register_system


@register_system("ramp", gym_id="safelearn-test/Ramp-v0", max_episode_steps=20)
class RampEnv(ControlAffineEnv):
    def __init__(self, dt=0.1, k_alpha=(2.0,), render_mode=None):
        barrier = HalfSpaceBarrier((-1.0,), -1.0, k_alpha=k_alpha, relative_degree=1)
        super().__init__(
            n=1, m=1, dt=dt, action_low=np.array([-1.0]), action_high=np.array([1.0]), barriers=barrier,
            integrator="euler", start={"start_x": (-0.5, 0.5)}, render_mode=render_mode,
        )

    def drift(self, x):
        return torch.zeros_like(x)

    def gain(self, x):
        return torch.ones(*x.shape, 1, dtype=x.dtype)

    def reward(self, x, u, x_next):
        return -x_next[..., 0] ** 2
'''


class NoDynamics(ControlAffineEnv):  # abstract: drift, gain and reward are missing
    pass


class OtherCar(MountainCarEnv):  # a concrete system class that is not registered
    pass


@pytest.fixture
def plugin_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A package on sys.path holding one system module that nothing else names; removed afterwards."""
    package = tmp_path / "plugin_systems"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "ramp.py").write_text(textwrap.dedent(PLUGIN))
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        yield "plugin_systems"
    finally:
        if "ramp" in SYSTEMS:
            unregister_system("ramp")
        for name in ("plugin_systems.ramp", "plugin_systems"):
            sys.modules.pop(name, None)


def test_a_new_module_is_discovered_registered_and_fulfils_the_contract(plugin_package: str) -> None:
    assert "ramp" not in SYSTEMS and "safelearn-test/Ramp-v0" not in gymnasium.registry
    assert import_submodules(plugin_package) == [f"{plugin_package}.ramp"]
    cls = SYSTEMS["ramp"]
    assert cls.__module__ == f"{plugin_package}.ramp" and cls.max_episode_steps == 20
    env = gymnasium.make("safelearn-test/Ramp-v0")
    assert type(env.unwrapped) is cls
    for check in CONTRACT:
        check(cls)


@pytest.mark.parametrize(
    ("source", "error"),
    [
        (PLUGIN.replace(", max_episode_steps=20", ""), "TypeError: register_system() missing 1 required"),
        (PLUGIN.replace("def drift(self, x):", "def drift(self, x)"), "SyntaxError: expected ':'"),
    ],
    ids=["registration", "syntax"],
)
def test_a_broken_module_is_skipped_with_a_warning_naming_it(
    plugin_package: str, tmp_path: Path, source: str, error: str
) -> None:
    """One broken system module leaves the others usable and says which module, where, and why."""
    broken = tmp_path / plugin_package / "slope.py"
    broken.write_text(textwrap.dedent(source).replace("ramp", "slope").replace("Ramp", "Slope"))
    try:
        with pytest.warns(SkippedModuleWarning) as record:
            assert import_submodules(plugin_package) == [f"{plugin_package}.ramp"]
        (message,) = [str(w.message) for w in record]
        assert message.startswith(f"skipped {plugin_package}.slope ({broken}:") and error in message, message
        assert "ramp" in SYSTEMS and "slope" not in SYSTEMS
    finally:
        sys.modules.pop(f"{plugin_package}.slope", None)


def test_the_package_imports_every_module_and_registers_every_system() -> None:
    """Every concrete ControlAffineEnv subclass defined in safelearn.envs is in SYSTEMS (none forgot the decorator)."""
    modules = import_submodules("safelearn.envs")
    assert {"safelearn.envs.base", "safelearn.envs.mountain_car", "safelearn.envs.pendulum"} <= set(modules)
    defined = {
        obj
        for name in modules
        for _, obj in inspect.getmembers(sys.modules[name], inspect.isclass)
        if issubclass(obj, ControlAffineEnv) and not inspect.isabstract(obj) and obj.__module__ == name
    }
    assert defined == set(SYSTEMS.values())
    assert SYSTEMS["mountain_car"] is MountainCarEnv and SYSTEMS["pendulum"] is PendulumEnv


def test_import_safelearn_is_enough_to_make_every_system() -> None:
    """In a fresh interpreter `import safelearn` alone imports every module of safelearn.envs and registers it."""
    code = (
        "import pkgutil, sys, gymnasium, safelearn\n"
        "envs = sys.modules['safelearn.envs']\n"
        "names = ['safelearn.envs.' + m.name for m in pkgutil.iter_modules(envs.__path__)]\n"
        "missing = [name for name in names if name not in sys.modules]\n"
        "assert not missing, missing\n"
        "ids = sorted(c.gym_id for c in envs.SYSTEMS.values())\n"
        "assert all(type(gymnasium.make(i).unwrapped).gym_id == i for i in ids)\n"
        "print(' '.join(ids))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == sorted(c.gym_id for c in SYSTEMS.values())
    assert {"safelearn/MountainCar-v0", "safelearn/Pendulum-v0"} <= set(out.stdout.split())


def test_registration_is_idempotent() -> None:
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        importlib.reload(safelearn.envs)
        register_system("mountain_car", gym_id="safelearn/MountainCar-v0", max_episode_steps=999)(
            MountainCarEnv
        )
    assert not [w for w in record if "Overriding environment" in str(w.message)]
    assert safelearn.envs.SYSTEMS is SYSTEMS
    assert SYSTEMS["mountain_car"] is MountainCarEnv and SYSTEMS["pendulum"] is PendulumEnv
    assert {(c.gym_id, c.max_episode_steps) for c in SYSTEMS.values()} >= {
        ("safelearn/MountainCar-v0", 999),
        ("safelearn/Pendulum-v0", 200),
    }
    for cls in SYSTEMS.values():
        assert cls.gym_id in gymnasium.registry
        assert gymnasium.spec(cls.gym_id).entry_point == f"{cls.__module__}:{cls.__qualname__}"


def test_unregister_removes_the_system_and_its_id() -> None:
    register_system("other_car", gym_id="safelearn-test/OtherCar-v0", max_episode_steps=5)(OtherCar)
    try:
        assert gymnasium.make("safelearn-test/OtherCar-v0").spec.max_episode_steps == 5
    finally:
        assert unregister_system("other_car") is OtherCar
    assert "other_car" not in SYSTEMS and "safelearn-test/OtherCar-v0" not in gymnasium.registry
    with pytest.raises(ValueError, match="no system named 'other_car'"):
        unregister_system("other_car")


@pytest.mark.parametrize(
    ("name", "kwargs", "cls", "match"),
    [
        ("other car", {}, OtherCar, "identifier"),
        ("other_car", {"gym_id": "no id with spaces"}, OtherCar, "gym_id"),
        ("other_car", {"max_episode_steps": 0}, OtherCar, "max_episode_steps"),
        ("other_car", {"max_episode_steps": 10.0}, OtherCar, "max_episode_steps"),
        ("other_car", {}, NoDynamics, "concrete ControlAffineEnv"),
        ("other_car", {}, np.ndarray, "concrete ControlAffineEnv"),
        ("mountain_car", {}, OtherCar, "registered as 'mountain_car'"),  # name taken by another class
        ("other_car", {"gym_id": "safelearn/Pendulum-v0"}, OtherCar, "already registered"),
        ("other_car", {"gym_id": "MountainCarContinuous-v0"}, OtherCar, "already registered"),
        ("car_again", {}, MountainCarEnv, "registered as 'mountain_car'"),  # a class under a second name
    ],
)
def test_register_rejects(name: str, kwargs: dict, cls: type, match: str) -> None:
    arguments = {"gym_id": "safelearn-test/OtherCar-v0", "max_episode_steps": 10} | kwargs
    before = dict(SYSTEMS), set(gymnasium.registry)
    with pytest.raises(ValueError, match=match):
        register_system(name, **arguments)(cls)
    assert (dict(SYSTEMS), set(gymnasium.registry)) == before


def test_register_rejects_a_class_defined_in_a_function() -> None:
    class Local(MountainCarEnv):
        pass

    with pytest.raises(ValueError, match="module level"):
        register_system("local", gym_id="safelearn-test/Local-v0", max_episode_steps=10)(Local)
    assert "local" not in SYSTEMS
