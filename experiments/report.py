"""MLflow runs -> results/: the curated tables, figures and REPORT.md of `make reproduce`.

Each section of the report names the sweep it comes from by its command (the parent run's ``command`` param,
compared without ``hydra…`` launcher settings and without its ``seed=`` list) and the artifact it needs; of the
FINISHED parents that match, the newest is used, and the report prints its exact command, its run id, commit,
whether the tree was dirty, and the seeds of every number (`make reproduce` runs 3 seeds or, with SEEDS, 5).
The sections themselves live with their experiments (`experiments.report_exp1`, …): each is a function
``write(source) -> lines of markdown`` that downloads what it needs through `Source`.

Usage: ``python -m experiments.report [--uri URI] [--out DIR]`` (defaults: the store and ``paths.results`` of the
composed config, so ``SAFELEARN_ROOT`` and ``MLFLOW_TRACKING_URI`` apply as they do to run.py).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from experiments.config import check_command_line
from safelearn import tracking


def normalise(command: str) -> tuple[str, ...]:
    """A command's overrides as a sorted tuple, launcher settings (``hydra…``) and the seed list dropped."""
    return tuple(sorted(o for o in command.split() if not o.startswith(("hydra", "seed="))))


def find_parent(uri: str, experiment: str, command: str, artifact: str) -> Any | None:
    """The newest FINISHED parent run of ``experiment`` started with ``command`` (as `normalise` compares
    commands) that holds ``artifact``."""
    want = normalise(command)
    for run in tracking.iter_runs(uri, experiment, "attributes.status = 'FINISHED'"):
        if "mlflow.parentRunId" in run.data.tags:
            continue
        if normalise(run.data.params.get("command", "")) != want:
            continue
        if artifact in tracking.list_artifacts(uri, run.info.run_id):
            return run
    return None


@dataclass
class Source:
    """One selected sweep: its parent run, its children, and the results folder sections write into."""

    uri: str
    parent: Any
    out: Path
    stem: str
    artifact: str

    def children(self) -> list[Any]:
        return [
            c for c in tracking.child_runs(self.uri, self.parent.info.run_id) if c.info.status == "FINISHED"
        ]

    def fetch(self, name: str, run: Any | None = None, target: str | None = None) -> Path:
        """Copy artifact ``name`` of ``run`` (default: the parent) into the results folder as ``target``."""
        run = run or self.parent
        dst = self.out / (target or name)
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copyfile(tracking.download_artifact(self.uri, run.info.run_id, name, tmp), dst)
        return dst

    def download(self, name: str, run: Any, folder: Path) -> Path:
        """Download artifact ``name`` of ``run`` into a scratch ``folder`` (not the results folder)."""
        return tracking.download_artifact(self.uri, run.info.run_id, name, folder)

    def command(self) -> str:
        """The parent's command line as it was run (launcher settings dropped)."""
        return f"python run.py -m {self.parent.data.params.get('command', '?')}"

    def provenance(self) -> str:
        tags = self.parent.data.tags
        seeds = sorted({int(c.data.params.get("seed", -1)) for c in self.children()})
        dirty = " (work tree dirty: uncommitted changes)" if tags.get("git_dirty") == "True" else ""
        return (
            f"MLflow parent run `{self.parent.info.run_id}`, commit `{tags.get('git_commit', '?')[:10]}`{dirty}, "
            f"{len(self.children())} finished child runs, seeds {', '.join(map(str, seeds))}."
        )


class Section(NamedTuple):
    """A report section: the sweep (experiment, exact command, artifact) and the function that writes it.

    A ``combined`` section draws on several sweeps: it names their commands and runs itself, and the report
    prints neither the command nor the provenance of the sweep that selects it.
    """

    experiment: str
    command: str
    artifact: str
    stem: str
    title: str
    write: Callable[[Source], list[str]]
    combined: bool = False


def sections() -> list[Section]:
    from experiments import report_exp1, report_rl  # the sections import this module's Section and Source
    from experiments.baselines import report as report_baselines

    return report_exp1.SECTIONS + report_rl.SECTIONS + report_baselines.SECTIONS


HEADER = [
    "# Results",
    "",
    "Written by `make reproduce` (`python -m experiments.report`) from the MLflow runs; every number below comes",
    "from the command under its heading, as mean ± sample standard deviation over the seeds named under each",
    "table (`make reproduce` runs the policy-optimisation sweeps over 3 seeds; `make reproduce SEEDS=0,1,2,3,4`",
    "over 5). The thesis columns are the thesis's printed values, shown only where the thesis has numbers for",
    "that system.",
    "",
]


def write_report(uri: str, out: Path) -> Path:
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    out.mkdir(parents=True, exist_ok=True)
    lines = list(HEADER)
    for section in sections():
        lines += [f"## {section.title}", ""]
        parent = find_parent(uri, section.experiment, section.command, section.artifact)
        if parent is None:
            lines += [f"(no finished sweep of `python run.py -m {section.command}` found in the store)", ""]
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
    uri = tracking.resolve_tracking_uri(args.uri or cfg.tracking.uri, cfg.paths.mlflow_db)
    print(f"wrote {write_report(uri, args.out or Path(cfg.paths.results))}")


if __name__ == "__main__":
    main()
