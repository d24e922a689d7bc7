"""``python -m experiments.report``: write results/ from the MLflow runs (`experiments.report.write`)."""

import os

from experiments.app import numerics

os.environ.update(numerics.pinned(os.environ))  # before torch loads (experiments.app.numerics)

from experiments.report.write import main

main()
