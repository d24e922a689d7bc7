"""A report section and the sweep it draws on: `Section` names the sweep and the artifact it needs, `Source` is
the selected sweep (its parent run, its children, the results folder), `find_parent` selects it.

Each section names the sweep it comes from by its experiment file (conf/experiment/<name>.yaml, recorded on the
parent run as the tag ``experiment_file``) and the artifact it needs. Of the FINISHED parents of that file
started without other overrides (launcher settings and the seed list aside: `make reproduce` runs 3 seeds or,
with SEEDS, 5), the newest is used, and the report prints its exact command, its run id, commit, whether the
tree was dirty, and the seeds of every number. A section's ``write(source) -> lines of markdown`` downloads what
it needs through `Source`.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from experiments.app import store
from experiments.app.sweep import EXPERIMENT_TAG


def extra_overrides(command: str) -> tuple[str, ...]:
    """The overrides of a command beyond its experiment file, launcher settings (``hydra…``) and seed list, as a
    sorted tuple: a sweep of a section has none."""
    skip = ("hydra", "seed=", "+experiment=", "experiment=")
    return tuple(sorted(o for o in command.split() if not o.startswith(skip)))


def find_parent(uri: str, experiment: str, sweep: str, artifact: str) -> Any | None:
    """The newest FINISHED parent run in the MLflow ``experiment`` of the experiment file ``sweep``, started
    without other overrides, that holds ``artifact``."""
    for run in store.iter_runs(
        uri, experiment, f"attributes.status = 'FINISHED' and tags.{EXPERIMENT_TAG} = '{sweep}'"
    ):
        if "mlflow.parentRunId" in run.data.tags or extra_overrides(run.data.params.get("command", "")):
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
    """A report section: its sweep (the MLflow experiment, the experiment file, the artifact it needs), the stem of
    its files in results/, its title and the function that writes it.

    A ``combined`` section draws on several sweeps: it names their commands and runs itself, and the report
    prints neither the command nor the provenance of the sweep that selects it.
    """

    experiment: str
    sweep: str
    artifact: str
    stem: str
    title: str
    write: Callable[[Source], list[str]]
    combined: bool = False
