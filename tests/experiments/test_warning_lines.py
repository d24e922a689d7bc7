import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np

import safelearn
from experiments.app import warning_lines

OWN = str(Path(safelearn.__file__).parent / "envs" / "base.py")


def test_the_projects_warnings_print_as_one_line_once_and_other_libraries_keep_pythons_format(monkeypatch):
    monkeypatch.setattr(warnings, "formatwarning", warnings.formatwarning)
    monkeypatch.setattr(warning_lines, "_printed", set())
    python_format = warnings.formatwarning
    warning_lines.install()
    texts = [
        warnings.formatwarning(UserWarning("the box is wide"), UserWarning, OWN, 12, "  w()") for _ in "abc"
    ]
    assert texts == ["warning: the box is wide\n", "", ""]
    other = np.__file__
    for _ in range(2):
        text = warnings.formatwarning(UserWarning("deprecated"), UserWarning, other, 7, "  w()")
        assert text == python_format(UserWarning("deprecated"), UserWarning, other, 7, "  w()")
        assert text.startswith(f"{other}:7: UserWarning: deprecated")


def test_a_warning_raised_again_after_the_filters_changed_is_printed_once():
    """As in a sweep: a check in experiments/tasks/checks.py warns for three jobs, with a catch_warnings between
    them (which resets Python's own registries): one line on stderr. Another library's warning, each time."""
    code = textwrap.dedent(
        """
        import warnings
        from experiments.app import warning_lines
        from experiments.tasks import checks

        warning_lines.install()
        for job in range(3):
            registry = vars(checks).setdefault("__warningregistry__", {})
            warnings.warn_explicit("the box is wide", UserWarning, checks.__file__, 149, checks.__name__, registry)
            warnings.warn_explicit("deprecated", UserWarning, "/elsewhere/lib.py", 7, "lib", {})
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert (
        done.stderr.splitlines()
        == ["warning: the box is wide"] + ["/elsewhere/lib.py:7: UserWarning: deprecated"] * 3
    )
