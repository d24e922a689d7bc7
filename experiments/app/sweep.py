"""The parent run of a multirun, in the launching process.

`launch` creates the parent (named after the command line, ``exp1 model=oracle zeta=0.01,0.1,1,10``; tags that
differ across the jobs list their values), tells the jobs its id and the swept keys through the environment
(`tracking.PARENT_ENV`, `runner.SWEPT_ENV`; every joblib/submitit worker inherits them), runs Hydra, and then
the task's assemble step, which sees every child (reused ones too). When the sweep is interrupted (SIGINT or
SIGTERM) or fails, joblib has already killed its loky workers, so their runs cannot end themselves: the children
still RUNNING are ended from here with the parent's status (KILLED on a signal); submitit_local jobs, which would
outlive the launcher, are sent SIGTERM first and end their own runs KILLED. It ends with one line naming
the parent run and where its table is.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from experiments.app import runner, store, tracking
from experiments.app.config import describe_overrides, experiment_file, swept_keys

EXPERIMENT_TAG = (
    "experiment_file"  # the parent's tag: the sweep's conf/experiment file, as the report finds it
)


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


def _local_job_controllers() -> list[int]:
    """PIDs of the submitit_local job controllers this process started (Linux /proc; none elsewhere)."""
    pids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()  # state, ppid, ...
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == os.getpid() and fields[0] != "Z" and b"submitit.local._local" in cmdline:
            pids.append(int(stat.parent.name))
    return pids


def stop_local_jobs(timeout: float = 60.0) -> int:
    """SIGTERM the submitit_local jobs of an interrupted sweep and wait for them to end; returns how many.

    joblib stops its own workers, but a submitit_local job is a controller process that outlives the launcher.
    Its controller forwards SIGTERM to the job, whose runs then end KILLED themselves (`experiments.app.signals`).
    """
    pids = _local_job_controllers()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout
    while set(pids) & set(_local_job_controllers()) and time.monotonic() < deadline:
        time.sleep(0.2)
    return len(pids)


def _run_jobs(main: Callable[[], Any]) -> None:
    try:
        main()
    except SystemExit as done:  # Hydra's main exits after a multirun
        if done.code not in (0, None):
            raise


def launch(main: Callable[[], Any], configs: list[DictConfig], overrides: list[str], command: str) -> None:
    """Run the multirun ``main`` (Hydra's main) under a parent run, then assemble its table; ``command`` is the
    user's command line without launcher settings. The parent is tagged with the experiment file of the command
    line (``experiment_file``, empty without one), which the report selects sweeps by."""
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
        tags={
            **parent_tags(configs),
            "git_commit": commit,
            "git_dirty": dirty,
            "sweep": swept,
            EXPERIMENT_TAG: experiment_file(overrides) or "",
        },
    )
    os.environ[runner.SWEPT_ENV] = ",".join(keys)
    try:
        with parent:
            parent.log_params({"overrides": " ".join(overrides), "command": command})
            try:
                _run_jobs(main)
            except BaseException as error:
                status = tracking.status_for(type(error))
                stop_local_jobs()  # before ending what is left RUNNING: a live job would overwrite it
                ended = store.end_children(uri, parent.run_id, status)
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
    tables = [a for a in store.list_artifacts(uri, parent.run_id) if a.endswith((".md", ".csv"))]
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
