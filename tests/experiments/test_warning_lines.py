import io
import warnings
from pathlib import Path

import numpy as np

import safelearn
from experiments.app import warning_lines


def test_the_projects_warnings_print_as_one_line_and_other_libraries_keep_pythons_format(monkeypatch):
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)
    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)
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


def test_the_projects_warnings_are_printed_once_per_text_and_others_each_time(monkeypatch):
    """A sweep checks every job, and each job checks again: the same text is printed once per process."""
    out = io.StringIO()

    def python_show(message, category, filename, lineno, file=None, line=None):  # as Python's, to ``out``
        out.write(warnings.formatwarning(message, category, filename, lineno, line))

    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)
    monkeypatch.setattr(warnings, "showwarning", python_show)
    monkeypatch.setattr(warning_lines, "_shown", set())
    monkeypatch.setattr(warning_lines, "_shows", [])
    warning_lines.install()
    own = str(Path(safelearn.__file__).parent / "envs" / "base.py")
    for text in ("barrier 'upper' has no authority", "barrier 'lower' has no authority") * 3:
        warnings.showwarning(UserWarning(text), UserWarning, own, 12)
    for _ in range(2):
        warnings.showwarning(UserWarning("deprecated"), UserWarning, np.__file__, 7, line="    warn(...)")
    lines = out.getvalue().splitlines()
    assert lines[:2] == [
        "warning: barrier 'upper' has no authority",
        "warning: barrier 'lower' has no authority",
    ]
    assert (
        lines[2:] == [f"{np.__file__}:7: UserWarning: deprecated", "  warn(...)"] * 2
    )  # each time, as Python
