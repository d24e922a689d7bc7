"""Test-session settings that must precede the first torch import."""

import os

# Busy-waiting OpenMP threads slow small matrix work 10-20x when the other core is loaded (as in CI's
# parallel sweeps); passive waiting removes that without changing any result.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
