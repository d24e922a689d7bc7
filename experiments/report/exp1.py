"""Experiment 1 sections of REPORT.md: Tables 4.3/4.4 (GP and oracle model), the explorer comparison (figure 4.6
protocol) on Mountain Car and on the pendulum. Every sentence is computed from the table printed beside it."""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from experiments.report.source import Section, Source
from experiments.tasks import aggregate, plots
from experiments.tasks import exp1 as e
from experiments.tasks.exp1_tables import (
    ALLOWED,
    CALIBRATION,
    ORACLE_LABEL,
    OURS,
    SAFE_ADMITTED,
    THESIS_COLUMN,
    UNSAFE_PAIRS,
    outcome,
)
from safelearn.metrics import CLASSES


def _pm(row: pd.Series, column: str, spec: str = ".1f") -> str:
    """``mean ± sd`` of a table cell (just the mean for one seed)."""
    text = f"{row[column]:{spec}}"
    sd = row[f"{column} sd"]
    return text + (f" ± {sd:{spec}}" if row["n_seeds"] > 1 and math.isfinite(sd) else "")


def operating_point(table: pd.DataFrame, model: str) -> list[str]:
    """The sentence on the thesis's operating point ζ = 0.1, p = 0.95, from the table's row there."""
    rows = table[(table[table.columns[0]] == (0.1 if table.columns[0] == "zeta" else 0.95))]
    if rows.empty:
        return []
    r = rows.iloc[0]
    thesis = (
        f" (thesis {r[outcome(SAFE_ADMITTED, THESIS_COLUMN)]:.1f} %)"
        if outcome(SAFE_ADMITTED, THESIS_COLUMN) in r.index
        else ""
    )
    return [
        f"At ζ = 0.1, p = 0.95 ({model}, {int(r['n_seeds'])} seeds): admitted unsafe pairs "
        f"{_pm(r, outcome(e.ADMIT_UNSAFE, OURS))} % of all pairs by the next-state label and "
        f"{_pm(r, outcome(e.ADMIT_UNSAFE, ORACLE_LABEL))} % by the oracle label; of the safe pairs, "
        f"{_pm(r, outcome(SAFE_ADMITTED, OURS))} % are admitted by the next-state label{thesis} and "
        f"{_pm(r, outcome(SAFE_ADMITTED, ORACLE_LABEL))} % by the oracle label; calibration violation rate among "
        f"admitted pairs {_pm(r, CALIBRATION, '.3f')} (allowed {r[ALLOWED]:.2f}).",
        "",
    ]


def _table_section(source: Source, model: str) -> list[str]:
    table = pd.read_csv(source.fetch(source.artifact, target=f"{source.stem}.csv"))
    swept = table.columns[0]
    lines = operating_point(table, model)
    ours = [outcome(cls, whose) for whose in (OURS, THESIS_COLUMN) for cls in CLASSES]
    ours = [c for c in table.columns if c in ours]
    label = [swept, "n_seeds", *ours]
    lines += ["By the next-state label h(x') ≥ 0 (thesis figure 4.5), percent of all pairs:", ""]
    lines += [aggregate.markdown(_with_spread(table, label)), ""]
    oracle = [outcome(cls, ORACLE_LABEL) for cls in CLASSES]
    cols = [
        swept,
        "n_seeds",
        *oracle,
        outcome(SAFE_ADMITTED, OURS),
        UNSAFE_PAIRS,
        CALIBRATION,
        ALLOWED,
    ]
    lines += [
        "By the oracle label CBC⁽²⁾(x, u) > ζ (what the constraint claims); the share of next-state-safe pairs",
        "admitted; the share of unsafe pairs in the set; calibration: the share of admitted pairs whose true",
        "CBC⁽²⁾ ≤ ζ, against the allowed 1 − p:",
        "",
        aggregate.markdown(_with_spread(table, cols)),
        "",
    ]
    fig = plots.sweep_bars(table, swept, f"{source.parent.data.params.get('command', '')}")
    fig.savefig(source.out / f"{source.stem}.png", dpi=120)
    lines += [f"![{source.stem}]({source.stem}.png)", ""]
    return lines + _pair_figure(source)


def _with_spread(table: pd.DataFrame, columns: list[str]) -> pd.DataFrame:
    keep = [
        c for c in table.columns if c in columns or any(c == f"{k} {s}" for k in columns for s in ("sd",))
    ]
    return table[keep]


def _pair_figure(source: Source) -> list[str]:
    """The pair-set outcome figure of seed 0 at the operating point p = 0.95, ζ = 0.1 (one pair set)."""
    for child in source.children():
        params = child.data.params
        at = float(params.get("zeta", "nan")) == 0.1 and float(params.get("p", "nan")) == 0.95
        if at and params.get("seed") == "0":
            target = source.fetch("pairs.png", child, f"{source.stem}_pairs.png")
            return [
                f"![pair outcomes at p = 0.95, ζ = 0.1, seed 0]({target.name})",
                "",
                "(seed 0's pair set.)",
                "",
            ]
    return []


def table_section(model: str) -> Callable[[Source], list[str]]:
    return lambda source: _table_section(source, model)


EXPLORERS_TEXT = [
    "Per explorer, over the same budget of proposals (mean ± sd over the seeds): data points gathered (incl. the",
    "seed data), unsafe states visited on the true system, share of proposals rejected, QP repairs (a proposal",
    "moved to the nearest admitted action) and fallbacks (no admissible action in the box), restarts (after",
    "`task.patience` consecutive rejections), failed verifications, RMSE of the posterior mean of F on a grid,",
    "and the final per-class shares of the fixed set's safe pairs admitted (admit_safe) and unsafe pairs admitted",
    "(admit_unsafe), by the next-state label and by the oracle label (true CBC⁽²⁾ > ζ), and the calibration rate.",
    "",
]


def explorer_sentence(table: pd.DataFrame) -> list[str]:
    """Unsafe visits and the final share of safe pairs admitted, per explorer, from the comparison table."""
    parts = [
        f"{r['explorer']}: {r[e.UNSAFE_VISITS] * r['n_seeds']:g} unsafe visits in {int(r['n_seeds'])} seeds, "
        f"{100 * r[e.ADMIT_SAFE]:.1f} ± {100 * r[f'{e.ADMIT_SAFE} sd']:.1f} % of the next-state-safe pairs "
        f"admitted ({100 * r[e.ADMIT_SAFE_ORACLE]:.1f} % of the oracle-safe ones), "
        f"{r[e.QP_REPAIRS]:.1f} QP repairs per run"
        for _, r in table.iterrows()
    ]
    return ["Per explorer: " + "; ".join(parts) + ".", ""]


def explorers_section(source: Source) -> list[str]:
    table = pd.read_csv(source.fetch("explorers.csv", target=f"{source.stem}.csv"))
    lines = [*EXPLORERS_TEXT, *explorer_sentence(table), aggregate.markdown(table), ""]
    return lines + _seed_band_figures(source)


def _seed_band_figures(source: Source) -> list[str]:
    """Figure 4.6 per explorer: mean over the seeds with a ± sd band, both labels."""
    by_explorer: dict[str, list[pd.DataFrame]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for child in source.children():
            name = child.data.params.get("explorer._target_", "explorer").rsplit(".", 1)[-1]
            folder = Path(tmp) / child.info.run_id
            folder.mkdir()
            by_explorer.setdefault(name, []).append(
                pd.read_csv(source.download("episodes.csv", child, folder))
            )
    lines = []
    suffix = source.stem.removeprefix("explorers")
    for name, frames in sorted(by_explorer.items()):
        stacked = pd.concat(frames)
        columns = ["episode"] + [e.ratio(label, c) for label in e.LABELS for c in CLASSES]
        grouped = stacked[columns].groupby("episode")
        mean, sd = grouped.mean().reset_index(), grouped.std(ddof=1).fillna(0.0).reset_index()
        title = f"{name}{suffix.replace('_', ' ')}: mean ± sd over {len(frames)} seeds"
        fig = plots.confusion_curves(mean, title=title, spread=sd)
        target = source.out / f"fig4_6_{name}{suffix}.png"
        fig.savefig(target, dpi=120)
        lines += [f"![figure 4.6 with {name}]({target.name})", ""]
    return lines


SECTIONS = [
    Section(
        "exp1",
        "exp1",
        "table4_3.csv",
        "table4_3",
        "Table 4.3: ζ sweep at p = 0.95 (GP model)",
        table_section("mvgp"),
    ),
    Section(
        "exp1_p",
        "exp1_p",
        "table4_4.csv",
        "table4_4",
        "Table 4.4: p sweep at ζ = 0.1 (GP model)",
        table_section("mvgp"),
    ),
    Section(
        "exp1_oracle",
        "exp1_oracle",
        "table4_3.csv",
        "table4_3_oracle",
        "Table 4.3 with the oracle model (true dynamics, zero variance)",
        table_section("oracle"),
    ),
    Section(
        "exp1_episodic",
        "exp1_episodic",
        "explorers.csv",
        "explorers",
        "Explorer comparison over the same budget (figure 4.6 protocol, Mountain Car)",
        explorers_section,
    ),
    Section(
        "explore_pendulum",
        "explore_pendulum",
        "explorers.csv",
        "explorers_pendulum",
        "Beyond the thesis: the same protocol on the inverted pendulum",
        explorers_section,
    ),
    Section(
        "exp1_cartpole",
        "exp1_cartpole",
        "table4_3.csv",
        "table4_3_cartpole",
        "Beyond the thesis: Table 4.3's ζ sweep on the cart-pole (four barriers at once)",
        table_section("mvgp"),
    ),
    Section(
        "explore_cartpole",
        "explore_cartpole",
        "explorers.csv",
        "explorers_cartpole",
        "Beyond the thesis: the explorer comparison on the cart-pole (four barriers at once)",
        explorers_section,
    ),
    Section(
        "exp1_quadrotor",
        "exp1_quadrotor",
        "table4_3.csv",
        "table4_3_quadrotor",
        "Beyond the thesis: Table 4.3's ζ sweep on the planar quadrotor (two inputs, three barriers)",
        table_section("mvgp"),
    ),
    Section(
        "explore_quadrotor",
        "explore_quadrotor",
        "explorers.csv",
        "explorers_quadrotor",
        "Beyond the thesis: the explorer comparison on the planar quadrotor (the filter as one SOCP in u ∈ R²)",
        explorers_section,
    ),
]
