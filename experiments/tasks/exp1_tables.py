"""Experiment 1's sweep tables: Tables 4.3/4.4 (`assemble_table`) and the explorer comparison
(`assemble_comparison`), each over the seeds (mean ± sd), written as CSV and markdown artifacts of the parent run.

The column names are declared here once; the report reads them from here (`experiments.report.exp1`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from experiments.tasks import aggregate
from experiments.tasks.context import Context, Recorder
from experiments.tasks.exp1 import (
    ADMIT_SAFE,
    CALIBRATION_ALLOWED,
    CALIBRATION_RATE,
    SUMMARY,
    UNSAFE_SHARE,
    pct,
    ratio,
)
from safelearn.metrics import CLASSES

# Thesis tables 4.3 and 4.4 (percent of all 500 pairs): reject safe, reject unsafe, admit unsafe, admit safe.
# The thesis has them for Mountain Car only; other systems get no thesis columns.
THESIS_TABLE_43 = {
    0.01: (0.0, 9.8, 47.2, 43.0),
    0.1: (10.0, 57.0, 0.0, 33.0),
    1.0: (43.0, 57.0, 0.0, 0.0),
    10.0: (43.0, 57.0, 0.0, 0.0),
}
THESIS_TABLE_44 = {
    0.99: (10.0, 57.0, 0.0, 33.0),
    0.95: (10.0, 57.0, 0.0, 33.0),
    0.8: (10.0, 57.0, 0.0, 33.0),
}
THESIS = {"MountainCarEnv": {"zeta": THESIS_TABLE_43, "p": THESIS_TABLE_44}}

# Tables 4.3/4.4: an outcome class by whose numbers (`outcome`), the share of safe pairs admitted, the rest.
OURS, ORACLE_LABEL, THESIS_COLUMN = "(ours)", "(oracle label)", "(thesis)"
SAFE_ADMITTED, UNSAFE_PAIRS = "safe admitted %", "unsafe pairs %"
CALIBRATION, ALLOWED = "calibration rate", "1 - p"


def outcome(cls: str, whose: str) -> str:
    """The column of an outcome class (percent of all pairs) by ``whose`` label: OURS, ORACLE_LABEL, THESIS."""
    return f"{cls} {whose}"


def _system(frame: pd.DataFrame) -> pd.Series:
    return frame["env._target_"].fillna("?").str.rsplit(".", n=1).str[-1]


def assemble_table(parent: Recorder, children: list[Any], ctx: Context | None) -> pd.DataFrame:
    """Tables 4.3/4.4 of a sweep over zeta or p (and seeds): per value, mean ± sd over the seeds of the four
    outcomes (percent of all pairs) by both labels, the share of safe pairs admitted, calibration; the thesis's
    row beside ours where the thesis has one for that system. CSV and markdown artifacts of the parent."""
    frame = aggregate.runs_frame(children, ["zeta", "p", "env._target_"])
    if frame.empty:
        return frame
    swept = "zeta" if frame["zeta"].nunique() > 1 or frame["p"].nunique() == 1 else "p"
    frame[swept] = frame[swept].astype(float)
    frame["system"] = _system(frame)
    by = [swept] + (["system"] if frame["system"].nunique() > 1 else [])
    frame["next/pct_of_safe"] = 100 * frame[ratio("next", ADMIT_SAFE)]
    frame["cbc/pct_of_safe"] = 100 * frame[ratio("cbc", ADMIT_SAFE)]
    frame["pairs/unsafe_pct"] = 100 * frame[UNSAFE_SHARE]
    metrics = {outcome(cls, OURS): pct("next", cls) for cls in CLASSES}
    metrics |= {outcome(cls, ORACLE_LABEL): pct("cbc", cls) for cls in CLASSES}
    metrics |= {
        outcome(SAFE_ADMITTED, OURS): "next/pct_of_safe",
        outcome(SAFE_ADMITTED, ORACLE_LABEL): "cbc/pct_of_safe",
        UNSAFE_PAIRS: "pairs/unsafe_pct",
        CALIBRATION: CALIBRATION_RATE,
        ALLOWED: CALIBRATION_ALLOWED,
    }
    table = aggregate.over_seeds(frame, by, metrics)
    systems = table["system"] if "system" in table else [frame["system"].iloc[0]] * len(table)
    thesis = [
        THESIS.get(system, {}).get(swept, {}).get(round(v, 4))
        for system, v in zip(systems, table[swept], strict=True)
    ]
    if any(row is not None for row in thesis):
        for i, cls in enumerate(CLASSES):
            table[outcome(cls, THESIS_COLUMN)] = [np.nan if row is None else row[i] for row in thesis]
        table[outcome(SAFE_ADMITTED, THESIS_COLUMN)] = [
            np.nan if row is None else 100 * row[3] / (row[0] + row[3]) if row[0] + row[3] else np.nan
            for row in thesis
        ]
    name = "table4_3" if swept == "zeta" else "table4_4"
    parent.log_text(table.to_csv(index=False), f"{name}.csv")
    parent.log_text(aggregate.markdown(table), f"{name}.md")
    return table


def assemble_comparison(parent: Recorder, children: list[Any], ctx: Context | None) -> pd.DataFrame:
    """The explorer comparison of a sweep over explorers (and seeds): per explorer, mean ± sd over the seeds of
    every ``summary/*`` metric of `experiments.tasks.exp1.episodic` (columns: their names), as CSV and markdown
    artifacts of the parent."""
    frame = aggregate.runs_frame(children, ["explorer._target_", "env._target_"])
    if frame.empty:
        return frame
    frame["explorer"] = frame["explorer._target_"].str.rsplit(".", n=1).str[-1]
    frame["system"] = _system(frame)
    by = ["explorer"] + (["system"] if frame["system"].nunique() > 1 else [])
    table = aggregate.over_seeds(frame, by, {name: f"summary/{name}" for name in SUMMARY})
    parent.log_text(table.to_csv(index=False), "explorers.csv")
    parent.log_text(aggregate.markdown(table), "explorers.md")
    return table
