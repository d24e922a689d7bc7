"""Experiment 2 and 3 sections of REPORT.md: the model-free and model-based policy-optimisation sweeps (tables,
return curves, trajectories with the unsafe region shaded) beside the thesis's description of each figure, and
the model-free vs model-based comparison of true-system data. Every sentence is computed from the table beside it.
"""

from __future__ import annotations

import io
import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd
from matplotlib.figure import Figure

from experiments.app import store
from experiments.report.source import Section, Source, find_parent
from experiments.tasks import aggregate
from experiments.tasks import safe_rl_summary as s
from experiments.tasks import safe_rl_tables as t

THESIS = {
    "exp2": (
        "Thesis (figures 4.7–4.10): the episodic returns converge in 8 episodes with and without the constraint; "
        "the unconstrained policy does not always drive the car to the goal; the constrained policy (λ = 0.05) "
        "reaches the goal without entering the unsafe region x1 < −0.8."
    ),
    "exp3": (
        "Thesis (figures 4.11–4.14): the returns converge, the model-based policies avoid the unsafe region, "
        "constrained or not, but never reach the goal."
    ),
    "exp3_pendulum": (
        "Thesis (figures 4.15–4.16): the returns increase over 100 episodes, but the learned policy drives the "
        "pendulum into the unsafe sector."
    ),
    "exp2_pendulum": "Not in the thesis: the model-free reference for the pendulum.",
    "exp3_cma": (
        "Not in the thesis: Experiment 3's protocol (the same GP, exploration and true-system data) with CMA-ES "
        "policy search over the thesis's actor-mean weights on GP-mean rollouts in place of the actor-critic, "
        "candidates ranked feasible first (`optimizer=cma`), with the thesis's chance constraint c < 0 (3.7) at "
        "every model step (`constraint = chance`) or the state margin h ≥ 0.05 (`constraint = state`)."
    ),
    "exp3_pendulum_cma": (
        "Not in the thesis: Experiment 3 on the pendulum with CMA-ES policy search (`optimizer=cma`) in place of "
        "the actor-critic, constrained by c < 0 (3.7) or by the state margin h ≥ 0.2 at every model step, "
        "evaluated without the shield."
    ),
    "exp2_shield": (
        "Not in the thesis: Experiment 2 with the policy's own actions on the true system passed through the "
        "CBF-QP filter (3.17) of the current GP (`task.shield=qp_filter`); compare the training unsafe visits with "
        "the unshielded table above."
    ),
}


OPTIMIZERS = {"ActorCriticOptimizer": "actor-critic", "CMAPolicySearch": "CMA-ES"}


def _count(row: pd.Series, column: str) -> str:
    return f"{round(row[column])}/{int(row['n_seeds'])}"


def row_label(row: pd.Series) -> str:
    """A table row's group: the optimiser, then λ where it has a multiplier, then any other swept knob."""
    keys = list(row.index[: list(row.index).index("n_seeds")])
    parts = [OPTIMIZERS.get(str(row["optimizer"]), str(row["optimizer"]))] if "optimizer" in keys else []
    has_lam = t.FINAL_LAM.label in row.index and not pd.isna(row[t.FINAL_LAM.label])
    for key in keys:
        if key == "lam" and has_lam:
            parts.append(f"λ = {row['lam']:g}")
        elif key not in ("optimizer", "lam"):
            parts.append(f"{key.split('.')[-1]} = {row[key]}")
    return ", ".join(parts)


def outcome_sentence(table: pd.DataFrame, key: str) -> list[str]:
    """Per group: seeds succeeding from every grid start (the goal, or `task.success_return`), safely, eval
    return and the worst start's, min state, unsafe visits in evaluation, training and exploration, and the
    chance constraint under the oracle along the evaluated steps, from the sweep's table."""
    (reached,) = [c for c in table.columns if c.startswith(t.SUCCESS_PREFIX) and c.endswith(t.SUCCESS_SUFFIX)]
    what = reached.removeprefix(t.SUCCESS_PREFIX).removesuffix(t.SUCCESS_SUFFIX)
    parts = []
    for _, r in table.iterrows():
        parts.append(_outcome(r, reached, what))
        if t.SHIELDED_RETURN.label in table.columns and not pd.isna(r[t.SHIELDED_RETURN.label]):
            parts[-1] += _shielded_outcome(r)
    return [f"Ours ({key}): " + "; ".join(parts) + ".", ""]


def _outcome(r: pd.Series, reached: str, what: str) -> str:
    """One group's outcome clause of `outcome_sentence`."""
    sd = f" ± {r[f'{t.EVAL_RETURN.label} sd']:.1f}" if r["n_seeds"] > 1 else ""
    unsafe = (t.EVAL_UNSAFE, t.TRAINING_UNSAFE, t.EXPLORATION_UNSAFE, t.ORACLE_VIOLATIONS)
    total = [r[column.label] * r["n_seeds"] for column in unsafe]
    return (
        f"{row_label(r)}: {_count(r, reached)} seeds reach {what} from every start in the final evaluation, "
        f"{_count(r, t.SAFELY.label)} without an unsafe state; eval return "
        f"{r[t.EVAL_RETURN.label]:.1f}{sd} (worst start {r[f'{t.WORST_RETURN.label} min']:.1f}), lowest state "
        f"{r[f'{t.MIN_STATE.label} min']:.3f}, unsafe states in evaluation {total[0]:g}, during training "
        f"{total[1]:g} and during exploration {total[2]:g}, evaluated steps breaking "
        f"the chance constraint under the oracle {total[3]:g} (all seeds)"
    )


def _shielded_outcome(r: pd.Series) -> str:
    """The clause of a group whose final policy was also evaluated behind the CBF-QP filter."""
    n = r["n_seeds"]
    sd = f" ± {r[f'{t.SHIELDED_RETURN.label} sd']:.1f}" if n > 1 else ""
    return (
        f"; deployed behind the CBF-QP filter, {_count(r, t.SHIELDED_SAFE.label)} "
        f"seeds without an unsafe state (unsafe states {r[t.SHIELDED_UNSAFE.label] * n:g}),"
        f" eval return {r[t.SHIELDED_RETURN.label]:.1f}{sd}, "
        f"{r[t.SHIELD_REPAIRS.label] * n:g} repairs and {r[t.SHIELD_FALLBACKS.label] * n:g} "
        "fallbacks (all seeds)"
    )


def rl_section(key: str) -> Callable[[Source], list[str]]:
    def write(source: Source) -> list[str]:
        table = pd.read_csv(source.fetch(source.artifact, target=f"{source.stem}.csv"))
        lines = [THESIS[key], "", *outcome_sentence(table, key), aggregate.markdown(table), ""]
        lines += timing(source.children())
        artifacts = _parent_artifacts(source)
        for name in sorted(a for a in artifacts if a.endswith(".png")):
            target = source.fetch(name, target=f"{source.stem}_{name.split('_', 1)[1]}")
            caption = name.removesuffix(".png").replace("_", " ")
            if name.startswith(f"{key.split('_')[0]}_trajectories_"):
                label = source.fetch(
                    name.replace(".png", ".txt"), target=f"{source.stem}_label.txt"
                ).read_text()
                caption = f"trajectories of the final policies, {label}"
            lines += [f"![{caption}]({target.name})", ""]
        (source.out / f"{source.stem}_label.txt").unlink(missing_ok=True)
        return lines

    return write


def timing(children: list) -> list[str]:
    """Where an iteration's time goes: the last iteration's ``time/*`` metrics, mean over the runs; and the CPU
    of the policy searches of a run (mean ± sd over the runs that searched). Times stay out of the tables."""
    times = pd.DataFrame(
        [{k[5:]: v for k, v in c.data.metrics.items() if k.startswith("time/")} for c in children]
    )
    if times.empty:
        return []
    wall = [name for name in times.columns if not name.endswith("_cpu")]  # a *_cpu is a CPU time, not a part
    parts = ", ".join(f"{name} {times[name].mean():.2f} s" for name in wall)
    cpu = "".join(f"; {name} {times[name].mean():.2f} s" for name in times.columns if name not in wall)
    total = times[wall].sum(axis=1).mean()
    lines = [f"Time of the last iteration, mean over {len(times)} runs: {parts} (total {total:.2f} s{cpu})."]
    searched = [c for c in children if c.data.metrics.get(s.SEARCH_CPU, 0.0) > 0]
    if searched:
        frame = pd.DataFrame([{**c.data.params, "cpu": c.data.metrics[s.SEARCH_CPU]} for c in searched])
        by = [k for k in t.GROUPS if k in frame.columns and frame[k].nunique() > 1]
        for key, group in frame.groupby(by) if by else [((), frame)]:
            label = ", ".join(f"{k.split('.')[-1]} = {v}" for k, v in zip(by, key, strict=True))
            sd = f" ± {group['cpu'].std():.1f}" if len(group) > 1 else ""
            lines.append(
                f"CPU of a run's policy searches{f' ({label})' if label else ''}: "
                f"{group['cpu'].mean():.1f}{sd} s over {len(group)} runs."
            )
    return [" ".join(lines), ""]


def _parent_artifacts(source: Source) -> list[str]:
    return store.list_artifacts(source.uri, source.parent.info.run_id)


COMPARISON = (
    # (system, approach, the sweep's experiment file, its MLflow experiment)
    ("Mountain Car", "model-free", "exp2", "exp2"),
    ("Mountain Car", "model-based", "exp3", "exp3"),
    ("Mountain Car", "model-based", "exp3_cma", "exp3"),
    ("pendulum", "model-free", "exp2_pendulum", "exp2"),
    ("pendulum", "model-based", "exp3_pendulum", "exp3"),
    ("pendulum", "model-based", "exp3_pendulum_cma", "exp3"),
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


def comparison_section(source: Source) -> list[str]:
    """True-system steps to the first (safe) success, model-free vs model-based and per optimiser, and the eval
    return against those steps."""
    rows, curves, sources = [], {}, []
    for system, approach, sweep, experiment in COMPARISON:
        parent = find_parent(source.uri, experiment, sweep, f"{experiment}.csv")
        if parent is None:
            continue
        part = Source(source.uri, parent, source.out, source.stem, f"{experiment}.csv")
        sources.append(f"- {system}, {approach}: `{part.command()}`; {part.provenance()}")
        children = part.children()
        frames = _episodes(part, children)
        for label, runs, row in comparison_rows(children, system, approach):
            rows.append(row)
            curves[label] = [frames[c.info.run_id] for c in runs]
    if not rows:
        return ["(no finished sweeps of Experiments 2 and 3 in the store)", ""]
    table = pd.DataFrame(rows)
    table.to_csv(source.out / f"{source.stem}.csv", index=False)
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
        ax.legend(fontsize="small")
    return fig


SECTIONS = [
    Section(
        "exp2",
        "exp2",
        "exp2.csv",
        "exp2",
        "Experiment 2: model-free policy optimisation, Mountain Car",
        rl_section("exp2"),
    ),
    Section(
        "exp2",
        "exp2_shield",
        "exp2.csv",
        "exp2_shield",
        "Beyond the thesis: Experiment 2 with the policy shielded by the CBF-QP filter",
        rl_section("exp2_shield"),
    ),
    Section(
        "exp2",
        "exp2_pendulum",
        "exp2.csv",
        "exp2_pendulum",
        "Beyond the thesis: Experiment 2 on the pendulum (model-free reference)",
        rl_section("exp2_pendulum"),
    ),
    Section(
        "exp3",
        "exp3",
        "exp3.csv",
        "exp3",
        "Experiment 3: model-based policy optimisation, Mountain Car",
        rl_section("exp3"),
    ),
    Section(
        "exp3",
        "exp3_cma",
        "exp3.csv",
        "exp3_cma",
        "Beyond the thesis: Experiment 3 with CMA-ES policy search, Mountain Car",
        rl_section("exp3_cma"),
    ),
    Section(
        "exp3",
        "exp3_pendulum",
        "exp3.csv",
        "exp3_pendulum",
        "Experiment 3: model-based policy optimisation, inverted pendulum",
        rl_section("exp3_pendulum"),
    ),
    Section(
        "exp3",
        "exp3_pendulum_cma",
        "exp3.csv",
        "exp3_pendulum_cma",
        "Beyond the thesis: Experiment 3 with CMA-ES policy search, inverted pendulum",
        rl_section("exp3_pendulum_cma"),
    ),
    Section(
        "exp3",
        "exp3",
        "exp3.csv",
        "comparison",
        "Model-free vs model-based: true-system data to the first success",
        comparison_section,
        combined=True,
    ),
]
