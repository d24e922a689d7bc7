"""Test-session settings that must precede the first torch import: the pinned numerics of every job."""

import os

from experiments.app import numerics

os.environ.update(numerics.pinned(os.environ))
