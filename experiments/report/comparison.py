"""The model-free vs model-based section of REPORT.md: true-system data to the first (safe) success per system,
approach and optimiser, and the eval return against those steps, from the sweeps of the Experiment 2-3 sections."""

from __future__ import annotations

import io
import math
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd
from matplotlib.figure import Figure

from experiments.report.source import Source, find_parent
from experiments.tasks import safe_rl_summary as s

OPTIMIZERS = {"ActorCriticOptimizer": "actor-critic", "CMAPolicySearch": "CMA-ES"}


COMPARISON = (
    # (system, approach, the sweep's experiment file and MLflow experiment, its table, its optimiser)
    ("Mountain Car", "model-free", "exp2", "exp2.csv", "actor-critic"),
    ("Mountain Car", "model-based", "exp3", "exp3.csv", "actor-critic"),
    ("Mountain Car", "model-based", "exp3_cma", "exp3.csv", "CMA-ES"),
    ("pendulum", "model-free", "exp2_pendulum", "exp2.csv", "actor-critic"),
    ("pendulum", "model-based", "exp3_pendulum", "exp3.csv", "actor-critic"),
    ("pendulum", "model-based", "exp3_pendulum_cma", "exp3.csv", "CMA-ES"),
)


def _group(run: Any) -> tuple[str, str]:
    """A run's optimiser (short name) and its group label: λ for an optimiser with a multiplier, else the
    constraint it searches under."""
    params = run.data.params
    optimizer = str(params.get("optimizer._target_", "")).rsplit(".", 1)[-1]
    if not math.isnan(run.data.metrics.get(s.LAM, math.nan)):
        return OPTIMIZERS.get(optimizer, optimizer), f"λ = {float(params.get('lam', 'nan')):g}"
    return OPTIMIZERS.get(optimizer, optimizer), f"constraint = {params.get('optimizer.constraint', '?')}"


def _mean_over_successes(runs: list, metric: str) -> tuple[int, float]:
    steps = [c.data.metrics.get(metric, math.nan) for c in runs]
    reached = [n for n in steps if not math.isnan(n)]
    return len(reached), (sum(reached) / len(reached) if reached else math.nan)


def comparison_rows(children: list, system: str, approach: str) -> list[tuple[str, list, dict[str, Any]]]:
    """Per group of one sweep's finished children (optimiser and λ or constraint): (curve label, its runs, its
    row of the comparison table).

    A seed's first (safe) success is `safe_rl_summary.TRUE_STEPS_TO_SAFE_SUCCESS` (`…TO_SUCCESS`; NaN: never); the
    means count only the seeds that succeeded, and `true steps in all` averages every seed's true-system steps.
    """
    groups: dict[tuple[str, str], list] = {}
    for child in children:
        groups.setdefault(_group(child), []).append(child)
    out = []
    for (optimizer, label), runs in sorted(groups.items()):
        safe, safe_steps = _mean_over_successes(runs, s.TRUE_STEPS_TO_SAFE_SUCCESS)
        reached, steps = _mean_over_successes(runs, s.TRUE_STEPS_TO_SUCCESS)
        row = {
            "system": system,
            "approach": approach,
            "optimiser": f"{optimizer}, {label}",
            "seeds": len(runs),
            "seeds with a safe success": safe,
            "true steps to the first safe success (mean over those)": safe_steps,
            "seeds with a success": reached,
            "true steps to the first success (mean over those)": steps,
            "true steps in all": sum(c.data.metrics.get(s.TRUE_STEPS, 0) for c in runs) / len(runs),
            "exploration unsafe visits": sum(c.data.metrics.get(s.EXPLORE_UNSAFE_VISITS, 0) for c in runs),
        }
        out.append((f"{system}, {approach}, {optimizer}, {label}", runs, row))
    return out


def committed_rows(
    table: pd.DataFrame | None, system: str, approach: str, optimiser: str
) -> list[dict[str, Any]]:
    """The rows of one sweep (its system, approach and optimiser) in the committed comparison table (none if
    there is no table)."""
    if table is None:
        return []
    mine = (table["system"] == system) & (table["approach"] == approach)
    mine &= table["optimiser"].str.startswith(f"{optimiser}, ")
    return table[mine].to_dict("records")


def comparison_section(source: Source) -> list[str]:
    """True-system steps to the first (safe) success, model-free vs model-based and per optimiser, and the eval
    return against those steps. A sweep the store lacks keeps its committed rows (not its curves)."""
    rows, curves, sources, fresh = [], {}, [], False
    path = source.out / f"{source.stem}.csv"
    committed = pd.read_csv(path) if path.is_file() else None
    for system, approach, sweep, table, optimiser in COMPARISON:
        parent = find_parent(source.uri, sweep, sweep, table)
        if parent is None:
            kept = committed_rows(committed, system, approach, optimiser)
            rows += kept
            if kept:
                sources.append(
                    f"- {system}, {approach}: as committed (no finished sweep of "
                    f"`python run.py -m +experiment={sweep}` in the store; not in the figure)"
                )
            continue
        fresh = True
        part = Source(source.uri, parent, source.out, source.stem, table)
        sources.append(f"- {system}, {approach}: `{part.command()}`; {part.provenance()}")
        children = part.children()
        frames = _episodes(part, children)
        for label, runs, row in comparison_rows(children, system, approach):
            rows.append(row)
            curves[label] = [frames[c.info.run_id] for c in runs]
    if not fresh:
        return ["(no finished sweeps of Experiments 2 and 3 in the store)", ""]
    table = pd.DataFrame(rows)
    table.to_csv(path, index=False)
    figure = _steps_figure(curves)
    figure.savefig(source.out / f"{source.stem}.png", dpi=120)
    text = io.StringIO()
    cells = table.map(lambda v: ("–" if math.isnan(v) else f"{v:.0f}") if isinstance(v, float) else v)
    cells.to_markdown(text, index=False, disable_numparse=True)
    return [
        "True-system steps counted as data: the policy episodes (model-free only) and safe exploration; the",
        "evaluation episodes are measurements and not counted. A success is the final-evaluation criterion at an",
        "evaluation after some iteration: from every grid start, the goal (Mountain Car) or 80 % of ε1·T",
        "(pendulum); a safe success also has no unsafe state. A seed that never succeeds has no step count.",
        "",
        text.getvalue(),
        "",
        f"![eval return against true-system steps]({source.stem}.png)",
        "",
        "From the sweeps of the sections above:",
        "",
        *sources,
        "",
    ]


def _episodes(source: Source, children: list) -> dict[str, pd.DataFrame]:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for child in children:
            folder = Path(tmp) / child.info.run_id
            folder.mkdir()
            out[child.info.run_id] = pd.read_csv(source.download("episodes.csv", child, folder))
    return out


def _steps_figure(curves: dict[str, list[pd.DataFrame]]) -> Figure:
    fig = Figure(figsize=(11.0, 4.0), layout="constrained")
    axes = dict(zip(("Mountain Car", "pendulum"), fig.subplots(1, 2), strict=True))
    for i, (label, frames) in enumerate(sorted(curves.items())):
        ax = axes[label.split(",")[0]]
        for j, frame in enumerate(frames):
            ax.plot(
                frame["true_steps"],
                frame["eval/return"],
                color=f"C{i}",
                alpha=0.6,
                lw=1,
                label=label.split(", ", 1)[1] if j == 0 else None,
            )
    for name, ax in axes.items():
        ax.set_title(name)
        ax.set_xlabel("true-system steps (policy + exploration)")
        ax.set_ylabel("eval return (mean action)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # a system whose sweeps are all kept as committed has no curves
            ax.legend(fontsize="small")
    return fig
