"""The report: MLflow runs -> results/ (tables, figures, REPORT.md), ``python -m experiments.report``.

A section is a `Section` (the sweep, the artifact, the writer) drawing on a `Source` (`experiments.report.source`);
each experiment's sections are in its module here (`exp1`, `rl`), listed by `experiments.report.write.sections`.
"""

from experiments.report.source import Section, Source, find_parent

__all__ = ["Section", "Source", "find_parent"]
