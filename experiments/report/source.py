"""A report section and the sweep it draws on: `Section` names the sweep and the artifact it needs, `Source` is
the selected sweep (its parent run, its children, the results folder), `find_parent` selects it.

Each section names the sweep it comes from by its command (the parent run's ``command`` param, compared without
``hydra…`` launcher settings and without its ``seed=`` list) and the artifact it needs; of the FINISHED parents
that match, the newest is used, and the report prints its exact command, its run id, commit, whether the tree
was dirty, and the seeds of every number (`make reproduce` runs 3 seeds or, with SEEDS, 5). A section's
``write(source) -> lines of markdown`` downloads what it needs through `Source`.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from experiments.app import store


def normalise(command: str) -> tuple[str, ...]:
    """A command's overrides as a sorted tuple, launcher settings (``hydra…``) and the seed list dropped."""
    return tuple(sorted(o for o in command.split() if not o.startswith(("hydra", "seed="))))


def find_parent(uri: str, experiment: str, command: str, artifact: str) -> Any | None:
    """The newest FINISHED parent run of ``experiment`` started with ``command`` (as `normalise` compares
    commands) that holds ``artifact``."""
    want = normalise(command)
    for run in store.iter_runs(uri, experiment, "attributes.status = 'FINISHED'"):
        if "mlflow.parentRunId" in run.data.tags:
            continue
        if normalise(run.data.params.get("command", "")) != want:
            continue
        if artifact in store.list_artifacts(uri, run.info.run_id):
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
        return [c for c in store.child_runs(self.uri, self.parent.info.run_id) if c.info.status == "FINISHED"]

    def fetch(self, name: str, run: Any | None = None, target: str | None = None) -> Path:
        """Copy artifact ``name`` of ``run`` (default: the parent) into the results folder as ``target``."""
        run = run or self.parent
        dst = self.out / (target or name)
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copyfile(store.download_artifact(self.uri, run.info.run_id, name, tmp), dst)
        return dst

    def download(self, name: str, run: Any, folder: Path) -> Path:
        """Download artifact ``name`` of ``run`` into a scratch ``folder`` (not the results folder)."""
        return store.download_artifact(self.uri, run.info.run_id, name, folder)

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
