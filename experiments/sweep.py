"""The parent run of a multirun, in the launching process.

`launch` creates the parent (named after the command line, ``exp1 model=oracle zeta=0.01,0.1,1,10``; tags that
differ across the jobs list their values), tells the jobs its id and the swept keys through the environment
(`tracking.PARENT_ENV`, `runner.SWEPT_ENV`; every joblib/submitit worker inherits them), runs Hydra, and then
the task's assemble step, which sees every child (reused ones too). When the sweep is interrupted (SIGINT or
SIGTERM) or fails, joblib has already killed its loky workers, so their runs cannot end themselves: the children
still RUNNING are ended from here with the parent's status (KILLED on a signal). It ends with one line naming
the parent run and where its table is.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

from omegaconf import DictConfig

from experiments import runner
from experiments.config import describe_overrides, swept_keys
from safelearn import tracking


def parent_tags(configs: list[DictConfig]) -> dict[str, str]:
    """The run tags of the jobs; a tag that differs across them lists its values (``env=MountainCarEnv,
    PendulumEnv``)."""
    values: dict[str, list[str]] = {}
    for cfg in configs:
        for key, value in runner.run_tags(cfg).items():
            values.setdefault(key, [])
            if str(value) not in values[key]:
                values[key].append(str(value))
    return {key: ",".join(v) for key, v in values.items()}


def _run_jobs(main: Callable[[], Any]) -> None:
    try:
        main()
    except SystemExit as done:  # Hydra's main exits after a multirun
        if done.code not in (0, None):
            raise


def launch(main: Callable[[], Any], configs: list[DictConfig], overrides: list[str], command: str) -> None:
    """Run the multirun ``main`` (Hydra's main) under a parent run, then assemble its table; ``command`` is the
    user's command line without launcher settings, which the report selects sweeps by."""
    cfg = configs[0]
    uri = runner.store_uri(cfg)
    keys = swept_keys(overrides)
    commit, dirty = tracking.git_commit(runner.ROOT)
    swept = describe_overrides(overrides, keys)
    parent = tracking.start_parent(
        uri,
        cfg.tracking.experiment,
        run_name=describe_overrides(overrides),
        artifact_root=cfg.paths.artifacts,
        tags={**parent_tags(configs), "git_commit": commit, "git_dirty": dirty, "sweep": swept},
    )
    os.environ[runner.SWEPT_ENV] = ",".join(keys)
    try:
        with parent:
            parent.log_params({"overrides": " ".join(overrides), "command": command})
            try:
                _run_jobs(main)
            except BaseException as error:
                status = tracking.status_for(type(error))
                ended = tracking.end_children(uri, parent.run_id, status)
                if isinstance(error, KeyboardInterrupt):
                    print(
                        f"sweep {parent.run_id} interrupted by {error}: it and {ended} unfinished job run(s) "
                        "ended KILLED; the same command resumes it (finished jobs are reused)",
                        file=sys.stderr,
                        flush=True,
                    )
                raise
            children = runner.assemble(cfg, parent)
    finally:
        os.environ.pop(tracking.PARENT_ENV, None)
        os.environ.pop(runner.SWEPT_ENV, None)
    reused = sum("resumed_from" in c.data.tags for c in children)
    tables = [a for a in tracking.list_artifacts(uri, parent.run_id) if a.endswith((".md", ".csv"))]
    where = (
        f"table {parent.artifact_uri}/{{{','.join(tables)}}}"
        if tables
        else "no table (the task assembles none)"
    )
    print(
        f"sweep {parent.run_id} ({describe_overrides(overrides)}) {parent.status}: {len(children)} job run(s), "
        f"{reused} reused | {where} | store {uri}, experiment {cfg.tracking.experiment}",
        flush=True,
    )
