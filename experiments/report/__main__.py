"""``python -m experiments.report``: write results/ from the MLflow runs (`experiments.report.write`)."""

from experiments.report.write import main

main()
