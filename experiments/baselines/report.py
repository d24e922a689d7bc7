"""The REPORT.md section of the SB3 baselines, beside the project's own policies.

It renders ``baselines.csv`` of the results folder (one row per run, written by ``make baselines`` with each run's
MLflow ids and commit), aggregated over the seeds per (system, algorithm, variant), and puts the project's rows
beside it from the tables the earlier sections of the same report wrote there (``exp2.csv``, ``exp3.csv``, …).
Without ``baselines.csv`` it says how to produce it. It is a combined section selected with the Experiment 3
sweep (as the model-free vs model-based comparison it extends), because its own data are the committed table:
a ``make reproduce`` on a store without baseline runs keeps them in the report.

``python -m experiments.baselines.report [--results DIR]`` rewrites only this section of ``DIR/REPORT.md``
(``make baselines`` runs it after training); `experiments.report` writes it with every other section.
"""

from __future__ import annotations

import argparse
import io
import math
from pathlib import Path

import pandas as pd
from omegaconf import OmegaConf

from experiments.app.schema import CONF_DIR
from experiments.report.rl import row_label
from experiments.report.source import Section, Source

TITLE = "Beyond the thesis: stable-baselines3 SAC and PPO on the same environments"
CSV = "baselines.csv"
SYSTEM_LABEL = {
    "mountain_car": "Mountain Car",
    "pendulum": "pendulum",
    "cartpole": "cart-pole",
    "quadrotor2d": "quadrotor",
}
PROJECT = (  # (system, approach, the table an earlier section wrote, its approach in comparison.csv)
    ("mountain_car", "model-free (exp2)", "exp2.csv", "model-free"),
    ("mountain_car", "model-free + CBF-QP shield (exp2)", "exp2_shield.csv", None),
    ("mountain_car", "model-based (exp3)", "exp3.csv", "model-based"),
    ("mountain_car", "model-based (exp3)", "exp3_cma.csv", "model-based"),
    ("pendulum", "model-free (exp2)", "exp2_pendulum.csv", "model-free"),
    ("pendulum", "model-based (exp3)", "exp3_pendulum.csv", "model-based"),
    ("pendulum", "model-based (exp3)", "exp3_pendulum_cma.csv", "model-based"),
    ("cartpole", "model-based (exp3)", "exp3_cartpole_cma.csv", "model-based"),
    ("quadrotor2d", "model-based (exp3)", "exp3_quadrotor_cma.csv", "model-based"),
)
FILTER_COLUMNS = ("training repairs", "training fallbacks (backup)", "deployed behind the filter: safely")


def _spread(values: pd.Series, digits: int = 0) -> str:
    values = values.dropna()
    if values.empty:
        return "–"
    sd = f" ± {values.std(ddof=1):.{digits}f}" if len(values) > 1 else ""
    return f"{values.mean():.{digits}f}{sd}"


def _first(values: pd.Series) -> str:
    """``k/n (mean steps over the k seeds that got there)``."""
    reached = values.dropna()
    mean = f" ({reached.mean():.0f})" if len(reached) else ""
    return f"{len(reached)}/{len(values)}{mean}"


def _variant(variant: str, runs: pd.DataFrame) -> str:
    if variant == "penalty":
        return f"penalty {runs['penalty_weight'].iloc[0]:g}"
    if variant == "shielded":
        weight = runs["intervention_weight"].iloc[0]
        return f"behind SafetyFilter, intervention {weight:g}" if weight > 0 else "behind SafetyFilter"
    return variant


def filter_cells(runs: pd.DataFrame) -> dict[str, str]:
    """The safety filter's columns of a group of runs (mean ± sd per seed; "–" without a filter)."""
    if "train_repairs" not in runs or runs["train_repairs"].isna().all():
        return dict.fromkeys(FILTER_COLUMNS, "–")
    deployed = runs["final_deployed_safe_success"]
    return {
        "training repairs": _spread(runs["train_repairs"]),
        "training fallbacks (backup)": f"{_spread(runs['train_fallbacks'])} ({_spread(runs['train_backups'])})",
        "deployed behind the filter: safely": f"{deployed.sum():.0f}/{len(runs)}",
    }


def baseline_rows(frame: pd.DataFrame) -> pd.DataFrame:
    """Per (system, algorithm, variant) over the seeds: the report's columns, as text."""
    rows = []
    for (system, algorithm, variant), runs in frame.groupby(["system", "algorithm", "variant"], sort=True):
        rows.append(
            {
                "system": SYSTEM_LABEL.get(system, system),
                "method": f"SB3 {algorithm.upper()}",
                "variant": _variant(variant, runs),
                "training steps": f"{runs['train_steps'].max():.0f}",
                "first success: seeds (mean steps)": _first(runs["steps_to_first_success"]),
                "first safe success: seeds (mean steps)": _first(runs["steps_to_first_safe_success"]),
                "training unsafe visits": _spread(runs["train_unsafe_visits"]),
                "final: seeds succeeding": f"{runs['final_success'].sum():.0f}/{len(runs)}",
                "final: safely": f"{runs['final_safe_success'].sum():.0f}/{len(runs)}",
                "final return": _spread(runs["final_return"], 1),
                "final unsafe states": _spread(runs["final_unsafe_states"]),
            }
            | filter_cells(runs)
        )
    return pd.DataFrame(rows)


def _success_column(table: pd.DataFrame) -> str:
    (column,) = [
        c
        for c in table.columns
        if c.startswith("seeds reaching ")
        and c != "seeds reaching it safely"
        and not c.endswith((" sd", " min", " max"))
    ]
    return column


def first_successes(folder: Path) -> dict[tuple[str, str, str], tuple[str, str]]:
    """(system label, approach, optimiser) -> (first success, first safe success) as ``k/n (mean steps)``, from
    the comparison section's comparison.csv."""
    if not (folder / "comparison.csv").is_file():
        return {}
    out = {}
    for _, r in pd.read_csv(folder / "comparison.csv").iterrows():
        cells = []
        for count, steps in (
            ("seeds with a success", "true steps to the first success (mean over those)"),
            ("seeds with a safe success", "true steps to the first safe success (mean over those)"),
        ):
            mean = "" if pd.isna(r[steps]) else f" ({r[steps]:.0f})"
            cells.append(f"{round(r[count])}/{r['seeds']}{mean}")
        out[(r["system"], r["approach"], r["optimiser"])] = (cells[0], cells[1])
    return out


def _first_from_table(r: pd.Series, success: str, n: int) -> tuple[str, str]:
    """(first success, first safe success) of a group the comparison section does not cover, from its own table:
    a final success implies a first one, so where every seed ends with one the count is n and the table's mean
    is over all of them; otherwise the count is unknown ("–")."""
    cells = []
    for final, steps in (
        (success, "true steps to first success"),
        ("seeds reaching it safely", "true steps to first safe success"),
    ):
        known = steps in r and round(r[final]) == n and not pd.isna(r[steps])
        cells.append(f"{n}/{n} ({r[steps]:.0f})" if known else "–")
    return cells[0], cells[1]


def project_rows(folder: Path) -> pd.DataFrame:
    """The project's policies per group (optimiser and λ or constraint) from the tables of the earlier sections
    (those that exist), judged on the same start grid."""
    rows, first = [], first_successes(folder)
    for system, approach, name, compared in PROJECT:
        if not (folder / name).is_file():
            continue
        table = pd.read_csv(folder / name)
        success = _success_column(table)
        for _, r in table.iterrows():
            n, label = int(r["n_seeds"]), row_label(r)
            sd = f" ± {r['eval return sd']:.1f}" if n > 1 and not math.isnan(r["eval return sd"]) else ""
            reached, safe = first.get((SYSTEM_LABEL[system], compared, label)) or _first_from_table(
                r, success, n
            )
            rows.append(
                {
                    "system": SYSTEM_LABEL[system],
                    "method": f"project, {approach}",
                    "variant": label,
                    "training steps": f"{r['true steps']:.0f}",
                    "first success: seeds (mean steps)": reached,
                    "first safe success: seeds (mean steps)": safe,
                    "training unsafe visits": f"{r['training unsafe visits'] + r['exploration unsafe visits']:.0f}",
                    "final: seeds succeeding": f"{round(r[success])}/{n}",
                    "final: safely": f"{round(r['seeds reaching it safely'])}/{n}",
                    "final return": f"{r['eval return']:.1f}{sd}",
                    "final unsafe states": f"{r['eval unsafe visits']:.0f}",
                }
                | dict.fromkeys(FILTER_COLUMNS, "–")
            )
    return pd.DataFrame(rows)


def sentences(frame: pd.DataFrame) -> list[str]:
    """One sentence per system, computed from the per-run table."""
    out = []
    for system, runs in frame.groupby("system", sort=True):
        parts = []
        for (algorithm, variant), r in runs.groupby(["algorithm", "variant"], sort=True):
            n, safe = len(r), int(r["steps_to_first_safe_success"].notna().sum())
            parts.append(
                f"{algorithm.upper()} {variant}: {safe}/{n} seeds reach a safe success during training, "
                f"{r['final_safe_success'].sum():.0f}/{n} end with one, {r['train_unsafe_visits'].sum():.0f} "
                f"unsafe training steps (all seeds)"
            )
            if variant == "shielded" and "train_repairs" in r:
                parts[-1] += (
                    f" (the filter: {r['train_repairs'].sum():.0f} repairs, {r['train_fallbacks'].sum():.0f} "
                    f"fallbacks of which {r['train_backups'].sum():.0f} backup overrides; deployed behind it "
                    f"{r['final_deployed_safe_success'].sum():.0f}/{n} succeed safely)"
                )
        out.append(f"{SYSTEM_LABEL.get(system, system)}: " + "; ".join(parts) + ".")
    return out


def budget_lines(frame: pd.DataFrame) -> list[str]:
    """The budget per run and the cost, from the table."""
    shielded = frame["variant"].eq("shielded").map({True: " behind the filter", False: ""})
    budgets = frame.assign(shielded=shielded).groupby(["system", "algorithm", "shielded"], sort=True)[
        "budget"
    ]
    text = ", ".join(
        f"{SYSTEM_LABEL.get(s, s)} {a.upper()}{f} {b:.0f}" for (s, a, f), b in budgets.first().items()
    )
    walls = (
        frame.groupby("parent_run_id", sort=False)["make_wall_s"].first() if "make_wall_s" in frame else []
    )
    wall = ", ".join(f"{w:.0f} s" for w in walls if not math.isnan(w))
    commands = "the whole command" if len(walls) == 1 else "the commands"
    return [
        f"Budget per run (training steps on the true system): {text}; rl-zoo's tuned budgets are SAC 50000 and "
        "PPO 20000 on MountainCarContinuous-v0, SAC 20000 and PPO 100000 on Pendulum-v1 (`conf/baselines.yaml`).",
        f"The {len(frame)} runs took {frame['wall_s'].sum():.0f} s of jobs"
        + (f", {wall} wall for {commands}" if wall else "")
        + ".",
    ]


def provenance(frame: pd.DataFrame) -> list[str]:
    """Where the rows come from: per command (an MLflow parent run), its runs and their commits."""
    lines = []
    for parent, runs in frame.groupby("parent_run_id", sort=False):
        commits = ", ".join(f"`{c}`" for c in sorted(runs["git_commit"].astype(str).unique()))
        seeds = ", ".join(map(str, sorted(runs["seed"].unique())))
        lines.append(
            f"MLflow parent run `{parent}` (`{runs['command'].iloc[0]}`), experiment `baselines`, commit {commits}, "
            f"{len(runs)} run{'s' * (len(runs) != 1)}, seeds {seeds}."
        )
    return lines


def render(folder: Path) -> list[str]:
    """The section's markdown lines from ``folder/baselines.csv`` and the project's tables in ``folder``."""
    if not (folder / CSV).is_file():
        return [
            f"(no `{CSV}` in the results folder: `make baselines` trains the baselines (35 minutes to 2 hours on 2 "
            f"idle cores) and writes it, then this section)",
            "",
        ]
    frame = pd.read_csv(folder / CSV)
    grid = OmegaConf.load(CONF_DIR / "env" / "mountain_car.yaml").geometry.evaluation.grid
    text = io.StringIO()
    table = pd.concat([baseline_rows(frame), project_rows(folder)], ignore_index=True)
    table.sort_values(["system"], kind="stable").to_markdown(text, index=False, disable_numparse=True)
    lines = [
        "`make baselines` (`" + frame["command"].iloc[0] + "`)",
        "",
        "What a user would pick instead: stable-baselines3 SAC and PPO with rl-zoo's tuned hyperparameters (SB3's",
        "defaults on the cart-pole and the quadrotor, which rl-zoo does not tune) on the same gymnasium environments",
        "(gymnasium's MountainCarContinuous-v0; the project's safelearn/Pendulum-v0, safelearn/CartPole-v0 and",
        "safelearn/Quadrotor2D-v0): unconstrained, with a penalty per step into the unsafe set (weights in",
        "`conf/baselines.yaml`), and behind the project's safety filter (`safelearn.wrappers.SafetyFilter` with its",
        "defaults: the CBF-QP filter (3.17) of a GP learned online from the seed data and every transition,",
        "p = 0.95, ζ = 0.1, and, where the system has one, the backup rule that makes the protected set invariant",
        'under the input limits, docs/reproduction.md; "intervention w": the agent\'s reward pays w times the',
        "filter's change of its action, as a fraction of the box). Every",
        "`eval_every` training steps the deterministic policy is run from the system's start grid",
        f"(`geometry.evaluation.grid`: {list(grid)} on Mountain Car; the quadrotor's 64 corners and its centre)",
        "through the library's `evaluate_policy`, the project's own evaluation: success means the goal",
        "(Mountain Car), the goal region held over the last `geometry.evaluation.hold` steps (cart-pole,",
        "quadrotor) or a return ≥ `geometry.evaluation.success_return` (pendulum) from every start, safe",
        "success also no unsafe state in any trajectory. A policy trained behind the filter is evaluated like",
        'every other one, on its own actions; "deployed behind the filter: safely" is its final evaluation',
        "behind the filter it trained with (that filter's final GP, which does not learn from evaluation).",
        "Steps count training steps only (evaluation is measurement). Per row: seeds that got there",
        "and the mean steps over those; training unsafe visits, repairs, fallbacks (of which backup overrides),",
        "final return and final unsafe states are mean ± sd per seed.",
        "",
        *budget_lines(frame),
        "",
        *sentences(frame),
        "",
        text.getvalue(),
        "",
        "The project's rows are the tables of the sections above, judged on the same grid; their true-system",
        "steps include safe exploration (\"training unsafe visits\" there: the policy's and the exploration's).",
        "",
    ]
    if (folder / "baselines.png").is_file():
        lines += ["![grid evaluation return against training steps](baselines.png)", ""]
        if (
            frame["parent_run_id"].nunique() > 1
        ):  # a later command replaced some rows, not the figure's curves
            first = frame["parent_run_id"].iloc[0]
            lines += [
                f"The figure is drawn by the command of parent run `{first}`: its curves of the rows a",
                "later command replaced are the earlier runs'.",
                "",
            ]
    return [*lines, *provenance(frame), ""]


def write(source: Source) -> list[str]:
    return render(source.out)


def replace_section(report: Path, lines: list[str]) -> None:
    """Replace this section of ``report`` (or append it) with ``lines``, leaving the rest as it is."""
    text = report.read_text() if report.is_file() else ""
    heading = f"## {TITLE}\n"
    body = heading + "\n" + "\n".join(lines)
    start = text.find(heading)
    if start < 0:
        text = text.rstrip("\n") + "\n\n" + body if text else body
    else:
        end = text.find("\n## ", start + len(heading))
        text = text[:start] + body + (text[end + 1 :] if end >= 0 else "")
    report.write_text(text)


SECTIONS = [Section("exp3", "exp3", "exp3.csv", "baselines", TITLE, write, combined=True)]


def main() -> None:
    parser = argparse.ArgumentParser(description="Rewrite the baselines section of REPORT.md")
    parser.add_argument("--results", type=Path, default=Path("results"), help="results folder")
    folder = parser.parse_args().results
    replace_section(folder / "REPORT.md", render(folder))
    print(f"wrote the section '{TITLE}' of {folder / 'REPORT.md'}")


if __name__ == "__main__":
    main()
