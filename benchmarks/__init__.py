"""Speed and scaling measurements (run as modules: python -m benchmarks.verify); not timed tests.

Importing the package pins the process settings of a job (`experiments.app.numerics`) before torch loads.
"""

import os

from experiments.app import numerics

os.environ.update(numerics.pinned(os.environ))
