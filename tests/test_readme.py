"""The README's safety-API example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _section(title: str) -> str:
    text = README.read_text()
    start = text.index(f"## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start : end if end > 0 else None]


def test_readme_safety_example_runs():
    (block,) = re.findall(r"```python\n(.*?)```", _section("The safety API"), flags=re.S)
    scope: dict = {}
    exec(compile(block, str(README), "exec"), scope)
    assert scope["check"].admit.shape == (2,) and scope["check"].admit.dtype == torch.bool
    assert torch.all(scope["var"] >= 0)


def test_readme_table_names_every_sweep_and_report_section():
    """The README's table has one row per sweep of the report: its experiment file and its section's title."""
    from experiments.report.write import sections

    table = _section("The experiments")
    for section in sections():
        assert f"| {section.title} |" in table, section.title
        if not section.combined:
            assert f"| `{section.sweep}` |" in table, section.sweep


def _block(language: str, containing: str) -> tuple[str, str]:
    """The README's one ``language`` code block containing ``containing``, and the path its first line names."""
    (block,) = [
        b for b in re.findall(rf"```{language}\n(.*?)```", README.read_text(), flags=re.S) if containing in b
    ]
    first = block.splitlines()[0]
    assert first.startswith("# "), first
    return block, first[2:].strip()


def test_readme_optimizer_runs_as_printed(tmp_path, monkeypatch):
    """The README's optimiser module and YAML, as printed: the runner builds it, it changes the policy it owns
    on either source (the contract), and Experiments 2 and 3 run it to the end."""
    import math
    import shutil
    import sys
    import types

    from experiments.app import config, runner
    from experiments.app.tracking import MemoryTracker
    from safelearn.agents.optimizers.base import PolicyOptimizer

    code, path = _block("python", "(PolicyOptimizer)")
    name = path.removesuffix(".py").replace("/", ".")
    module = types.ModuleType(name)
    monkeypatch.setitem(sys.modules, name, module)  # where the YAML's _target_ finds it
    exec(compile(code, str(README), "exec"), module.__dict__)
    text, yaml_path = _block("yaml", f"_target_: {name}.")
    conf = tmp_path / "conf"
    shutil.copytree(config.CONF_DIR, conf)
    (tmp_path / yaml_path).write_text(text)
    monkeypatch.setattr(config, "CONF_DIR", conf)
    choice = Path(yaml_path).stem
    tiny = ["episodes=1", "horizon=30", "task.n_init=30", "task.explore_horizon=10", f"optimizer={choice}"]
    x = torch.tensor([[-0.5, 0.0], [-0.7, 0.02]], dtype=torch.float64)
    for experiment in ("exp2", "exp3"):
        (cfg,) = config.check_command_line([f"+experiment={experiment}", *tiny, "+optimizer.horizon=20"])
        ctx = runner.build(cfg)
        assert isinstance(ctx.optimizer, PolicyOptimizer) and type(ctx.optimizer).__module__ == name
        before = ctx.optimizer.policy.mean_action(x)
        summary = runner.build_task(cfg.task)(ctx, MemoryTracker())
        assert not torch.equal(ctx.optimizer.policy.mean_action(x), before)  # improve changed the policy
        assert summary["summary/eval_starts"] > 0 and math.isnan(summary["summary/lam"])


def test_readme_system_runs_as_printed(tmp_path, monkeypatch):
    """The README's system module and YAML, as printed: it registers, fulfils the contract (tests/envs/contract.py)
    and runs Experiment 1 and Experiment 3 with CMA-ES (tiny sizes)."""
    import shutil
    import sys
    import types

    from experiments.app import config, runner
    from experiments.app.tracking import MemoryTracker
    from safelearn.envs import SYSTEMS, unregister_system
    from tests.envs.contract import CONTRACT

    code, path = _block("python", "(ControlAffineEnv)")
    name = path.removesuffix(".py").replace("/", ".")
    module = types.ModuleType(name)
    # where gymnasium's entry point and the YAML's _target_ find it
    monkeypatch.setitem(sys.modules, name, module)
    exec(compile(code, str(README), "exec"), module.__dict__)
    try:
        system = SYSTEMS["slope"]
        for check in CONTRACT:
            check(system)
        text, yaml_path = _block("yaml", f"_target_: {name}.")
        conf = tmp_path / "conf"
        shutil.copytree(config.CONF_DIR, conf)
        (tmp_path / yaml_path).write_text(text)
        monkeypatch.setattr(config, "CONF_DIR", conf)
        runs = (
            ["+experiment=exp1", "task.n_pairs=40", "task.n_init=30"],
            ["+experiment=exp3_cma", "episodes=1", "optimizer.generations=2", "optimizer.popsize=4"],
        )
        for command in runs:
            (cfg,) = config.check_command_line([*command, "env=slope"])
            ctx = runner.build(cfg)
            summary = runner.build_task(cfg.task)(ctx, MemoryTracker())
            assert all(isinstance(v, float) for v in summary.values()) and summary
    finally:
        unregister_system("slope")
