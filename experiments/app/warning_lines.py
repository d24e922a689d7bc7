"""The project's own warnings as one line, ``warning: <message>``, once per message and process.

Python prints a warning as ``path:line: UserWarning: <message>`` followed by the source line that raised it,
which tells a user nothing they can act on, and prints it again once a filter has changed (every
``warnings.catch_warnings`` resets the registries that "default" and "once" keep): a sweep's pre-flight and each
of its jobs printed the same line again. Warnings raised inside `safelearn` or `experiments` are formatted as one
line, and a text already printed by this process as nothing; every other library's keep Python's format. Only the
printed text changes: a warning is still a warning to filters, ``-W error`` and pytest.
"""

from __future__ import annotations

import warnings
from pathlib import Path

_OWN = tuple(str(Path(__file__).resolve().parents[2] / package) for package in ("safelearn", "experiments"))
_python_format = warnings.formatwarning
_printed: set[str] = set()


def _format(message, category, filename, lineno, line=None) -> str:
    if not str(Path(filename).resolve()).startswith(_OWN):
        return _python_format(message, category, filename, lineno, line)
    text = str(message)
    if text in _printed:
        return ""
    _printed.add(text)
    return f"warning: {text}\n"


def install() -> None:
    """Print the project's warnings as one line, each text once (idempotent)."""
    warnings.formatwarning = _format
