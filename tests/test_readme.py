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
