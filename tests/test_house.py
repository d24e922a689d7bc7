"""The house rules, read from the source with `ast`: the library below, the experiment definitions above it, the
application and the report on top, each importing only downwards, without cycles; the library free of the
application's frameworks; no module over 400 lines and no function over 60 in safelearn/ or experiments/."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("safelearn", "experiments")
FRAMEWORKS = ("mlflow", "hydra", "omegaconf", "matplotlib")  # the application's, never the library's
# What each layer may import of ours (the first matching prefix decides).
LAYERS = {
    "safelearn": ("safelearn",),
    "experiments.errors": (),
    "experiments.tasks": ("safelearn", "experiments.errors", "experiments.tasks"),
    "experiments.app": ("safelearn", "experiments.errors", "experiments.tasks", "experiments.app"),
    "experiments.report": PACKAGES,
    "experiments.baselines": PACKAGES,  # the stable-baselines3 baselines (merged from their branch): application level
    "experiments.filter_check": ("safelearn",),  # a command on the library alone
    "experiments": (),
}


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))}


def _imports(module: str) -> set[str]:
    """The modules a module imports (anywhere in it), ours resolved to the module rather than its names."""
    out = set()
    for node in ast.walk(ast.parse(MODULES[module].read_text())):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            base = node.module if not node.level else module.rsplit(".", node.level)[0] + f".{node.module}"
            names = {f"{base}.{alias.name}" for alias in node.names}
            out |= {name for name in names if name in MODULES} or {base}
            out |= {base} if not names <= set(MODULES) else set()
    return out


def _layer(module: str) -> str:
    return next(layer for layer in LAYERS if module == layer or module.startswith(f"{layer}."))


def test_every_module_imports_only_its_own_layer_and_those_below():
    upward = []
    for module in MODULES:
        allowed = LAYERS[_layer(module)]
        for name in _imports(module):
            ours = name.split(".")[0] in PACKAGES
            if ours and not any(name == a or name.startswith(f"{a}.") for a in allowed):
                upward.append(f"{module} -> {name}")
    assert upward == []


def test_the_library_imports_none_of_the_applications_frameworks():
    found = [
        f"{m} -> {name}"
        for m in MODULES
        if m.startswith("safelearn")
        for name in _imports(m)
        if name.split(".")[0] in FRAMEWORKS
    ]
    assert found == []


def test_no_import_cycle():
    graph = {m: {n for n in _imports(m) if n in MODULES and n != m} for m in MODULES}
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    cycles = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for child in sorted(graph[module]):
            if state.get(child) == 1:
                cycles.append(" -> ".join([*path[path.index(child) :], child]))
            elif child not in state:
                visit(child, [*path, child])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycles == []


@pytest.mark.parametrize("module", sorted(MODULES), ids=str)
def test_modules_and_functions_stay_small(module):
    source = MODULES[module].read_text()
    assert len(source.splitlines()) <= 400
    long = [
        f"{node.name} ({node.end_lineno - node.lineno + 1} lines)"
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno - node.lineno >= 60
    ]
    assert long == []
