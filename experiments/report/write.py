"""MLflow runs -> results/: the curated tables, figures and REPORT.md of `make reproduce`.

The sections live with their experiments' report modules (`experiments.report.exp1`, `experiments.report.rl`);
`sections` lists them in the order of REPORT.md.

Usage: ``python -m experiments.report [--uri URI] [--out DIR]`` (defaults: the store and ``paths.results`` of the
composed config, so ``SAFELEARN_ROOT`` and ``MLFLOW_TRACKING_URI`` apply as they do to run.py).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from experiments.app import store
from experiments.app.config import check_command_line
from experiments.baselines import report as baselines
from experiments.report import exp1, rl
from experiments.report.source import Section, Source, find_parent


def sections() -> list[Section]:
    """Every section of REPORT.md, in order."""
    return exp1.SECTIONS + rl.SECTIONS + baselines.SECTIONS


HEADER = [
    "# Results",
    "",
    "Written by `make reproduce` (`python -m experiments.report`) from the MLflow runs; every number below comes",
    "from the command under its heading, as mean ± sample standard deviation over the seeds named under each",
    "table (`make reproduce` runs the policy-optimisation sweeps over 5 seeds, `make reproduce SEEDS=0,1,2` over",
    "3). The thesis columns are the thesis's printed values, shown only where the thesis has numbers for",
    "that system.",
    "",
]


def write_report(uri: str, out: Path) -> Path:
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    out.mkdir(parents=True, exist_ok=True)
    lines = list(HEADER)
    for section in sections():
        lines += [f"## {section.title}", ""]
        parent = find_parent(uri, section.experiment, section.sweep, section.artifact)
        if parent is None:
            lines += [
                f"(no finished sweep of `python run.py -m +experiment={section.sweep}` found in the store)",
                "",
            ]
            continue
        source = Source(uri, parent, out, section.stem, section.artifact)
        if not section.combined:
            lines += [f"`{source.command()}`", ""]
        lines += section.write(source)
        if not section.combined:
            lines += [source.provenance(), ""]
    report = out / "REPORT.md"
    report.write_text("\n".join(lines))
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uri", default=None, help="tracking URI (default: as run.py resolves it)")
    parser.add_argument("--out", default=None, type=Path, help="output folder (default: paths.results)")
    args = parser.parse_args()
    (cfg,) = check_command_line([])  # the paths group owns the store and the results folder
    uri = store.resolve_tracking_uri(args.uri or cfg.tracking.uri, cfg.paths.mlflow_db)
    print(f"wrote {write_report(uri, args.out or Path(cfg.paths.results))}")
