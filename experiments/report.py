"""MLflow runs -> results/: the curated tables, figures and REPORT.md of `make reproduce`.

For each sweep kind it takes the newest FINISHED parent run that holds the assembled table, downloads the
tables (CSV and markdown), draws the figures beside the thesis values, and writes REPORT.md with the commands
that produced every number.

Usage: ``python -m experiments.report [--uri URI] [--out DIR]`` (defaults: the store and ``paths.results`` of the
composed config, so ``SAFELEARN_ROOT`` and ``MLFLOW_TRACKING_URI`` apply as they do to run.py).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd

from experiments.config import check_command_line
from experiments.exp1 import markdown
from safelearn import plots, tracking

SECTIONS = (
    # (experiment, artifact, model tag, title, command)
    (
        "exp1",
        "table4_3.csv",
        "mvgp",
        "Table 4.3: ζ sweep at p = 0.95 (GP model)",
        "run.py -m +experiment=exp1",
    ),
    (
        "exp1",
        "table4_4.csv",
        "mvgp",
        "Table 4.4: p sweep at ζ = 0.1 (GP model)",
        "run.py -m +experiment=exp1_p",
    ),
    (
        "exp1",
        "table4_3.csv",
        "oracle",
        "Table 4.3 with the oracle model (true dynamics, zero variance)",
        "run.py -m +experiment=exp1 model=oracle",
    ),
    (
        "exp1_episodic",
        "explorers.csv",
        "mvgp",
        "Explorer comparison over the same budget (figure 4.6 protocol)",
        "run.py -m +experiment=exp1_episodic",
    ),
    (
        "exp1_episodic",
        "explorers.csv",
        "mvgp",
        "Beyond the thesis: the same protocol on the inverted pendulum",
        "run.py -m +experiment=explore_pendulum",
    ),
)


def newest_parent(uri: str, experiment: str, artifact: str, model: str, env: str) -> Any | None:
    """The newest finished parent run of ``experiment`` for ``model`` and ``env`` that holds ``artifact``."""
    for run in tracking.iter_runs(uri, experiment, "attributes.status = 'FINISHED'"):
        tags = run.data.tags
        if "mlflow.parentRunId" in tags or tags.get("model") != model or tags.get("env") != env:
            continue
        if artifact in tracking.list_artifacts(uri, run.info.run_id):
            return run
    return None


def _fetch(uri: str, run: Any, name: str, dst: Path) -> Path:
    with tempfile.TemporaryDirectory() as tmp:
        local = tracking.download_artifact(uri, run.info.run_id, name, tmp)
        target = dst / name
        shutil.copyfile(local, target)
    return target


def write_report(uri: str, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Results",
        "",
        "Written by `make reproduce` (`python -m experiments.report`) from the MLflow runs; every number below",
        "comes from the command under its heading. Percentages of all 500 pairs unless said otherwise; the",
        "thesis column is the thesis's printed value.",
        "",
    ]
    for experiment, artifact, model, title, command in SECTIONS:
        env = "PendulumEnv" if "pendulum" in command else "MountainCarEnv"
        run = newest_parent(uri, experiment, artifact, model, env)
        lines += [f"## {title}", "", f"`python {command}`", ""]
        if run is None:
            lines += ["(no finished sweep found in the store)", ""]
            continue
        stem = (
            Path(artifact).stem
            + ("" if model == "mvgp" else f"_{model}")
            + ("_pendulum" if env == "PendulumEnv" else "")
        )
        table = pd.read_csv(_fetch(uri, run, artifact, Path(tempfile.gettempdir())))
        table.to_csv(out / f"{stem}.csv", index=False)
        if artifact == "table4_3.csv":
            lines += _operating_point(table, model)
        if artifact.startswith("table"):
            swept = table.columns[0]
            label = [swept] + [c for c in table.columns if c.endswith(("(ours)", "(thesis)"))]
            oracle = [swept] + [c for c in table.columns if c.endswith("(oracle label)")]
            oracle += ["calibration rate", "1 - p"]
            lines += ["By the next-state label h(x') ≥ 0 (thesis figure 4.5), ours beside the thesis:", ""]
            lines += [markdown(table[label]), ""]
            lines += [
                "By the oracle label CBC⁽²⁾(x, u) > ζ (what the constraint claims), and calibration: the share",
                "of admitted pairs whose true CBC⁽²⁾ ≤ ζ, against the allowed 1 − p:",
                "",
                markdown(table[oracle]),
                "",
            ]
        else:
            lines += [
                "Per explorer, over the same budget of proposals: data points gathered (incl. the seed data),",
                "unsafe states visited on the true system, share of proposals rejected, QP repairs (a proposal",
                "moved to the nearest admitted action) and fallbacks (no admissible action in the box),",
                "restarts (after `task.patience` consecutive rejections), failed verifications, RMSE of the",
                "posterior mean of F on a grid, and the final per-class shares of the fixed set's safe pairs",
                "admitted (admit_safe) and unsafe pairs admitted (admit_unsafe), by the next-state label and by",
                "the oracle label (true CBC⁽²⁾ > ζ), and the calibration rate. A pair inside the unsafe set that",
                "is leaving it fast can satisfy the exponential CBF condition (CBC⁽²⁾ > ζ) while its next state",
                "is still unsafe: admitted by the constraint, unsafe by the next-state label. Exploration itself",
                "never visits such states (unsafe_visits).",
                "",
                markdown(table),
                "",
            ]
        lines += [
            f"MLflow parent run `{run.info.run_id}`, commit `{run.data.tags.get('git_commit', '?')[:10]}`.",
            "",
        ]
        if artifact.startswith("table"):
            swept = table.columns[0]
            fig = plots.sweep_bars(table, swept, title)
            fig.savefig(out / f"{stem}.png", dpi=120)
            lines += [f"![{title}]({stem}.png)", ""]
            lines += _pair_figure(uri, run, out, stem)
        else:
            lines += _episodic_figures(uri, run, out, stem)
    report = out / "REPORT.md"
    report.write_text("\n".join(lines))
    return report


def _operating_point(table: pd.DataFrame, model: str) -> list[str]:
    """Computed summary at the thesis's operating point ζ = 0.1, p = 0.95."""
    row = table[table["zeta"] == 0.1]
    if row.empty:
        return []
    r = row.iloc[0]
    safe_next = r["admit_safe (ours)"] + r["reject_safe (ours)"]
    safe_cbc = r["admit_safe (oracle label)"] + r["reject_safe (oracle label)"]
    thesis_safe = r["admit_safe (thesis)"] + r["reject_safe (thesis)"]
    ours, cbc = 100 * r["admit_safe (ours)"] / safe_next, 100 * r["admit_safe (oracle label)"] / safe_cbc
    return [
        f"At ζ = 0.1, p = 0.95 ({model}): admitted unsafe pairs {r['admit_unsafe (ours)']:.1f}% by the next-state",
        f"label and {r['admit_unsafe (oracle label)']:.1f}% by the oracle label; safe pairs admitted",
        f"{ours:.1f}% of the next-state-safe ones (thesis",
        f"{100 * r['admit_safe (thesis)'] / thesis_safe:.1f}%) and {cbc:.1f}%"
        " of the oracle-safe ones; calibration violations among admitted pairs "
        f"{r['calibration rate']:.3f} (allowed {r['1 - p']:.2f}).",
        "",
    ]


def _pair_figure(uri: str, parent: Any, out: Path, stem: str) -> list[str]:
    """The pair-set outcome figure of the sweep's child at the thesis's operating point p = 0.95, ζ = 0.1."""
    for child in tracking.child_runs(uri, parent.info.run_id):
        params = child.data.params
        if float(params.get("zeta", "nan")) == 0.1 and float(params.get("p", "nan")) == 0.95:
            target = out / f"{stem}_pairs.png"
            with tempfile.TemporaryDirectory() as tmp:
                shutil.copyfile(tracking.download_artifact(uri, child.info.run_id, "pairs.png", tmp), target)
            return [f"![pair outcomes at p = 0.95, ζ = 0.1]({target.name})", ""]
    return []


def _episodic_figures(uri: str, parent: Any, out: Path, stem: str) -> list[str]:
    lines = []
    for child in tracking.child_runs(uri, parent.info.run_id):
        name = child.data.params.get("explorer._target_", "explorer").rsplit(".", 1)[-1]
        target = out / f"fig4_6_{name}{stem.removeprefix('explorers')}.png"
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copyfile(tracking.download_artifact(uri, child.info.run_id, "fig4_6.png", tmp), target)
        lines += [f"![figure 4.6 with {name}]({target.name})", ""]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uri", default=None, help="tracking URI (default: as run.py resolves it)")
    parser.add_argument("--out", default=None, type=Path, help="output folder (default: paths.results)")
    args = parser.parse_args()
    (cfg,) = check_command_line([])  # the paths group owns the store and the results folder
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    uri = tracking.resolve_tracking_uri(args.uri or cfg.tracking.uri, cfg.paths.mlflow_db)
    print(f"wrote {write_report(uri, args.out or Path(cfg.paths.results))}")


if __name__ == "__main__":
    main()
