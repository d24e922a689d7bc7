"""The README's Python example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_safety_example_runs():
    (block,) = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    scope: dict = {}
    exec(compile(block, str(README), "exec"), scope)
    assert scope["check"].admit.shape == (2,) and scope["check"].admit.dtype == torch.bool
    assert torch.all(scope["var"] >= 0)
