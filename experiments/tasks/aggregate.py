"""Sweep children -> tables over seeds: every number a sweep publishes is a mean with its spread and seed count.

`runs_frame` turns the FINISHED child runs of a parent into one row per run (chosen params + all metrics);
`over_seeds` groups those rows by the swept keys and reports, per metric, the mean, the sample standard deviation
(ddof = 1; 0 for one seed) and min/max over the seeds, with ``n_seeds``; `markdown` renders such a table with
``mean ± sd`` cells. Column names: ``<name>`` is the mean, ``<name> sd``, ``<name> min``, ``<name> max``.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

SPREADS = ("sd", "min", "max")


def runs_frame(children: list[Any], params: Sequence[str]) -> pd.DataFrame:
    """One row per FINISHED child: the given params (strings, as MLflow stores them), ``seed`` and all metrics."""
    rows = []
    for run in children:
        if run.info.status != "FINISHED":
            continue
        row: dict[str, Any] = {k: run.data.params.get(k) for k in params}
        row["seed"] = int(run.data.params.get("seed", -1))
        row.update(run.data.metrics)
        rows.append(row)
    return pd.DataFrame(rows)


def over_seeds(frame: pd.DataFrame, by: Sequence[str], metrics: dict[str, str]) -> pd.DataFrame:
    """Group ``frame`` by ``by`` and summarise each metric over the seeds of a group.

    Args:
        frame: rows of `runs_frame`.
        by: the swept keys (one row of the result per combination), in the order given.
        metrics: output column name -> metric name in ``frame``.

    Returns:
        ``by`` columns, ``n_seeds``, then per output column its mean and ``sd``/``min``/``max`` columns.
    """
    out = []
    for key, group in frame.groupby(list(by), sort=True, dropna=False):
        values = dict(zip(by, key if isinstance(key, tuple) else (key,), strict=True))
        row: dict[str, Any] = {**values, "n_seeds": int(group["seed"].nunique())}
        for name, metric in metrics.items():
            column = group[metric].astype(float) if metric in group else pd.Series([np.nan])
            row[name] = float(column.mean())
            row[f"{name} sd"] = float(column.std(ddof=1)) if len(column) > 1 else 0.0
            row[f"{name} min"] = float(column.min())
            row[f"{name} max"] = float(column.max())
        out.append(row)
    return pd.DataFrame(out)


def markdown(table: pd.DataFrame, digits: dict[str, str] | None = None, spread: str = "sd") -> str:
    """Render a table as markdown; a column with a ``<name> sd`` partner shows ``mean ± sd`` (or ``min–max`` with
    ``spread="range"``); spread columns themselves are not shown. ``digits`` maps a column to a format spec
    (default ``.3g``; percentages ``.1f`` when the name says so)."""
    digits = digits or {}
    shown = [c for c in table.columns if not c.endswith(tuple(f" {s}" for s in SPREADS))]

    def fmt(column: str, value: Any) -> str:
        if isinstance(value, str) or value is None or (isinstance(value, float) and np.isnan(value)):
            return str(value)
        spec = digits.get(
            column,
            ".1f" if "%" in column or column.endswith(("(ours)", "(thesis)", "(oracle label)")) else ".3g",
        )
        if isinstance(value, int | np.integer) or (float(value).is_integer() and spec == ".3g"):
            return f"{value:g}"
        return f"{value:{spec}}"

    cells = {}
    for column in shown:
        col = []
        for i, value in enumerate(table[column]):
            text = fmt(column, value)
            multi = table["n_seeds"].iloc[i] > 1
            if (
                spread == "sd"
                and f"{column} sd" in table
                and multi
                and np.isfinite(table[f"{column} sd"].iloc[i])
            ):
                text += f" ± {fmt(column, table[f'{column} sd'].iloc[i])}"
            elif spread == "range" and f"{column} min" in table and multi:
                lo, hi = table[f"{column} min"].iloc[i], table[f"{column} max"].iloc[i]
                text += f" ({fmt(column, lo)}–{fmt(column, hi)})"
            col.append(text)
        cells[column] = col
    buffer = io.StringIO()
    pd.DataFrame(cells).to_markdown(buffer, index=False, stralign="right", disable_numparse=True)
    return buffer.getvalue() + "\n"
