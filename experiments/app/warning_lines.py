"""The project's own warnings as one line, ``warning: <message>``, once per message and process.

Python prints a warning as ``path:line: UserWarning: <message>`` followed by the source line that raised it,
which tells a user nothing they can act on. Warnings raised inside `safelearn` or `experiments` are printed as
one line; every other library's keep Python's format.
"""

from __future__ import annotations

import warnings
from pathlib import Path

_OWN = tuple(str(Path(__file__).resolve().parents[2] / package) for package in ("safelearn", "experiments"))
_python_format = warnings.formatwarning


def _format(message, category, filename, lineno, line=None) -> str:
    if str(Path(filename).resolve()).startswith(_OWN):
        return f"warning: {message}\n"
    return _python_format(message, category, filename, lineno, line)


def install() -> None:
    """Print the project's warnings as one line (idempotent)."""
    warnings.formatwarning = _format
