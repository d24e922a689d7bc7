"""Test-session settings that must precede the first torch import (the pinned numerics of every job), and the
order of the tests: the long ones (``e2e``, ``slow``) first, so that two xdist workers finish together."""

import os

from experiments.app import numerics

os.environ.update(numerics.pinned(os.environ))


def pytest_collection_modifyitems(items: list) -> None:
    """Long tests first (a stable sort): xdist hands out the rest as the workers come free."""
    items.sort(key=lambda item: not (item.get_closest_marker("e2e") or item.get_closest_marker("slow")))
