"""The project's own warnings as one line, ``warning: <message>``, once per message and process.

Python prints a warning as ``path:line: UserWarning: <message>`` followed by the source line that raised it,
which tells a user nothing they can act on, and repeats it once a filter has changed (every
``warnings.catch_warnings`` does): a sweep's pre-flight and each of its jobs would print the same line again.
Warnings raised inside `safelearn` or `experiments` are printed as one line, each text once; every other
library's keep Python's format and rules.
"""

from __future__ import annotations

import warnings
from pathlib import Path

_OWN = tuple(str(Path(__file__).resolve().parents[2] / package) for package in ("safelearn", "experiments"))
_python_format = warnings.formatwarning
_shown: set[str] = set()
_shows: list = []  # what printed warnings before install() (the last is the one `_show` passes them on to)


def _own(filename: str) -> bool:
    return str(Path(filename).resolve()).startswith(_OWN)


def _format(message, category, filename, lineno, line=None) -> str:
    if _own(filename):
        return f"warning: {message}\n"
    return _python_format(message, category, filename, lineno, line)


def _show(message, category, filename, lineno, file=None, line=None) -> None:
    if _own(filename):
        if str(message) in _shown:
            return
        _shown.add(str(message))
    _shows[-1](message, category, filename, lineno, file, line)


def install() -> None:
    """Print the project's warnings as one line, each text once (idempotent)."""
    if warnings.showwarning is not _show:
        _shows.append(warnings.showwarning)
    warnings.formatwarning, warnings.showwarning = _format, _show
