"""MLflow runs -> results/: the curated tables, figures and REPORT.md of `make reproduce`.

The sections live with their experiments' report modules (`experiments.report.exp1`, `experiments.report.rl`);
`sections` lists them in the order of REPORT.md.

Usage: ``python -m experiments.report [--uri URI] [--out DIR]`` (defaults: the store and ``paths.results`` of the
composed config, so ``SAFELEARN_ROOT`` and ``MLFLOW_TRACKING_URI`` apply as they do to run.py). It never deletes
committed results: a section whose sweep the store lacks keeps its committed text, and a store with none of the
sweeps (or no store) leaves the folder as it was and exits 1. It prints each section it wrote and each it kept.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import NamedTuple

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


class Written(NamedTuple):
    """What `write_report` did: the report it wrote (None: nothing, the store holds none of its sweeps), the
    sections it wrote from the store (title -> parent run id) and those it kept as committed (title -> the
    experiment file whose sweep the store lacks)."""

    report: Path | None
    wrote: dict[str, str]
    kept: dict[str, str]


def committed_sections(report: Path) -> dict[str, list[str]]:
    """The sections of an existing REPORT.md by title, each its lines from its heading to the next heading."""
    blocks: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in report.read_text().split("\n") if report.is_file() else []:
        if line.startswith("## "):
            current = blocks.setdefault(line[3:], [])
        if current is not None:
            current.append(line)
    return blocks


def write_report(uri: str, out: Path) -> Written:
    """REPORT.md (and each section's tables and figures) in ``out`` from the newest finished sweeps in the store.

    A section whose sweep the store lacks keeps its committed text (a placeholder if ``out`` has none), so a
    store with part of the sweeps never deletes the rest; a store with none of them leaves ``out`` as it was.
    """
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    report = out / "REPORT.md"
    committed = committed_sections(report)
    lines, wrote, kept = list(HEADER), {}, {}
    for section in sections():
        parent = find_parent(uri, section.experiment, section.sweep, section.artifact)
        if parent is None:
            kept[section.title] = section.sweep
            missing = [
                f"(no finished sweep of `python run.py -m +experiment={section.sweep}` found in the store)",
                "",
            ]
            lines += committed.get(section.title, [f"## {section.title}", "", *missing])
            continue
        out.mkdir(parents=True, exist_ok=True)
        wrote[section.title] = parent.info.run_id
        lines += [f"## {section.title}", ""]
        source = Source(uri, parent, out, section.stem, section.artifact)
        if not section.combined:
            lines += [f"`{source.command()}`", ""]
        lines += section.write(source)
        if not section.combined:
            lines += [source.provenance(), ""]
    if not wrote:
        return Written(None, wrote, kept)
    report.write_text("\n".join(lines))
    return Written(report, wrote, kept)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uri", default=None, help="tracking URI (default: as run.py resolves it)")
    parser.add_argument("--out", default=None, type=Path, help="output folder (default: paths.results)")
    args = parser.parse_args()
    (cfg,) = check_command_line([])  # the paths group owns the store and the results folder
    uri = store.resolve_tracking_uri(args.uri or cfg.tracking.uri, cfg.paths.mlflow_db)
    out = args.out or Path(cfg.paths.results)
    database = store.sqlite_path(uri)
    if database is not None and not database.is_file():  # looking creates no store
        raise SystemExit(f"nothing written: there is no store at {database}; {out} is as it was")
    written = write_report(uri, out)
    for title, run_id in written.wrote.items():
        print(f"wrote  {title} (parent run {run_id})")
    for title, sweep in written.kept.items():
        print(f"kept   {title} (as committed: no finished sweep of +experiment={sweep} in the store)")
    if written.report is None:
        raise SystemExit(
            f"nothing written: the store {uri} holds none of the report's sweeps; {out} is as it was"
        )
    print(
        f"wrote {written.report}: {len(written.wrote)} section(s) from the store {uri}, {len(written.kept)} kept"
    )
