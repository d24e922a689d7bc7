"""The one error of the experiments: a config value outside what is allowed, as one line.

Raised by the application's config checks (`experiments.app.config`) and by the experiments' checks of their own
task keys against the built system (`experiments.tasks.checks`); run.py prints it and exits 2 before any run
exists.
"""

from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """A config value outside its allowed set: ``key=value: what is allowed`` (``key: ...`` without a value)."""

    def __init__(self, key: str, value: Any, allowed: str) -> None:
        super().__init__(f"{key}: {allowed}" if value is Ellipsis else f"{key}={value}: {allowed}")
        self.key, self.value, self.allowed = key, value, allowed
