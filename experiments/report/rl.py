"""Experiment 2 and 3 sections of REPORT.md: the model-free and model-based policy-optimisation sweeps (tables,
return curves, trajectories with the unsafe region shaded) beside the thesis's description of each figure, and
the model-free vs model-based comparison of true-system data. Every sentence is computed from the table beside it.
"""

from __future__ import annotations

from collections.abc import Callable

import pandas as pd

from experiments.app import store
from experiments.report.comparison import OPTIMIZERS, comparison_section
from experiments.report.source import Section, Source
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
    "exp3_cartpole_cma": (
        "Not in the thesis: Experiment 3's protocol on the cart-pole (gymnasium's CartPole-v1 physics, four "
        "barriers: both track ends and both pole limits) with CMA-ES over an affine state feedback, started from "
        "an LQR of the GP's mean linearised at the target and searched on GP-mean rollouts from the start box's "
        "16 corners and 16 random draws, under the joint chance constraint (3.7) of all four barriers at every "
        "model step; success: every one of the 81 grid starts holds |x − 2| ≤ 0.1 m and |θ| ≤ 0.05 rad over "
        "the last 50 of 250 steps."
    ),
    "exp3_quadrotor_cma": (
        "Not in the thesis: Experiment 3's protocol on the planar quadrotor (safe-control-gym's 2-D quadrotor with "
        "Crazyflie constants, two thrust inputs, three barriers: the floor z ≥ 0.1 and the tilt |θ| ≤ 0.5) with "
        "CMA-ES over an affine state feedback, started from an LQR of the GP's mean linearised at the target and "
        "searched on GP-mean rollouts under the joint chance constraint (3.7) of all three barriers; success: every "
        "one of the 65 starts (the hover box's corners and centre) holds ‖(x, z) − (1.0, 0.2)‖ ≤ 0.1 and "
        "|θ| ≤ 0.1 over the last 50 of 250 steps."
    ),
    "exp2_shield": (
        "Not in the thesis: Experiment 2 with the policy's own actions on the true system passed through the "
        "CBF-QP filter (3.17) of the current GP (`task.shield=qp_filter`); compare the training unsafe visits with "
        "the unshielded table above."
    ),
}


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
        "exp2_shield",
        "exp2_shield",
        "exp2.csv",
        "exp2_shield",
        "Beyond the thesis: Experiment 2 with the policy shielded by the CBF-QP filter",
        rl_section("exp2_shield"),
    ),
    Section(
        "exp2_pendulum",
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
        "exp3_cma",
        "exp3_cma",
        "exp3.csv",
        "exp3_cma",
        "Beyond the thesis: Experiment 3 with CMA-ES policy search, Mountain Car",
        rl_section("exp3_cma"),
    ),
    Section(
        "exp3_pendulum",
        "exp3_pendulum",
        "exp3.csv",
        "exp3_pendulum",
        "Experiment 3: model-based policy optimisation, inverted pendulum",
        rl_section("exp3_pendulum"),
    ),
    Section(
        "exp3_pendulum_cma",
        "exp3_pendulum_cma",
        "exp3.csv",
        "exp3_pendulum_cma",
        "Beyond the thesis: Experiment 3 with CMA-ES policy search, inverted pendulum",
        rl_section("exp3_pendulum_cma"),
    ),
    Section(
        "exp3_cartpole_cma",
        "exp3_cartpole_cma",
        "exp3.csv",
        "exp3_cartpole_cma",
        "Beyond the thesis: Experiment 3 with CMA-ES policy search, cart-pole (four barriers)",
        rl_section("exp3_cartpole_cma"),
    ),
    Section(
        "exp3_quadrotor_cma",
        "exp3_quadrotor_cma",
        "exp3.csv",
        "exp3_quadrotor_cma",
        "Beyond the thesis: Experiment 3 with CMA-ES policy search, planar quadrotor (two inputs, three barriers)",
        rl_section("exp3_quadrotor_cma"),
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
