import warnings
from pathlib import Path

import numpy as np

import safelearn
from experiments.app import warning_lines


def test_the_projects_warnings_print_as_one_line_and_other_libraries_keep_pythons_format(monkeypatch):
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)
    python_format = warnings.formatwarning
    warning_lines.install()
    own = str(Path(safelearn.__file__).parent / "envs" / "base.py")
    other = np.__file__
    text = warnings.formatwarning(
        UserWarning("the box is wide"), UserWarning, own, 12, "    warnings.warn(...)"
    )
    assert text == "warning: the box is wide\n"
    text = warnings.formatwarning(UserWarning("deprecated"), UserWarning, other, 7, "    warnings.warn(...)")
    assert text == python_format(UserWarning("deprecated"), UserWarning, other, 7, "    warnings.warn(...)")
    assert text.startswith(f"{other}:7: UserWarning: deprecated")
