"""SIGINT and SIGTERM sent to a real sweep end every run KILLED and leave no process; a rerun resumes it."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from harness import ROOT, Store, job_env, run_command

pytestmark = pytest.mark.e2e

ROLLOUT = ["-m", "env=pendulum", "explorer=random", "horizon=200"]
JOBLIB = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
SUBMITIT = ["hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10"]


def group_members(pgid: int) -> list[int]:
    """The live processes of a process group (zombies excluded)."""
    members = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            members.append(int(stat.parent.name))
    return members


def start(tmp_path: Path, *args: str) -> subprocess.Popen:
    """run.py in a process group of its own (as a shell job), output to files (a full pipe would block it)."""
    out, err = (tmp_path / "stdout.txt").open("w"), (tmp_path / "stderr.txt").open("w")
    return subprocess.Popen(
        run_command(*args), cwd=ROOT, env=job_env(tmp_path), stdout=out, stderr=err, start_new_session=True
    )


def wait_for(store: Store, ready, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, "the sweep ended before it could be interrupted"
        try:
            if ready(store.children()):
                return
        except Exception:  # the store is being created or is busy: ask again
            pass
        time.sleep(0.2)
    raise AssertionError("the sweep never reached the state to interrupt")


def interrupt(proc: subprocess.Popen, signum: int, to_group: bool) -> int:
    """Send ``signum`` (to the whole group, as a terminal's Ctrl-C does, or to the launching process only, as
    ``kill``/``docker stop`` do); returns the exit code once no process of the group is left."""
    try:
        (os.killpg if to_group else os.kill)(proc.pid, signum)
        code = proc.wait(timeout=120)
        deadline = time.monotonic() + 120  # workers end their runs in the store: slow on a loaded machine
        while group_members(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert group_members(proc.pid) == [], "a worker survived"
        return code
    finally:
        if group_members(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)


def assert_all_ended_killed(store: Store) -> None:
    runs = store.runs()
    assert [r.info.status for r in runs if r.info.status == "RUNNING"] == []
    (parent,) = store.parents()
    assert parent.info.status == "KILLED"
    assert store.children() and all(c.info.status in ("KILLED", "FINISHED") for c in store.children())


@pytest.mark.slow
@pytest.mark.parametrize(
    ("launcher", "signum", "to_group"),
    [
        (JOBLIB, signal.SIGINT, True),  # Ctrl-C: every process of the group, the loky workers too
        ([], signal.SIGTERM, False),  # kill PID with the basic launcher: the job runs in that process
        ([], signal.SIGINT, True),
        (SUBMITIT, signal.SIGTERM, False),  # the job controllers would outlive the launcher
    ],
    ids=["joblib-SIGINT-group", "basic-SIGTERM", "basic-SIGINT-group", "submitit-SIGTERM"],
)
def test_a_signal_ends_every_run_killed(tmp_path, store, launcher, signum, to_group):
    proc = start(tmp_path, *ROLLOUT, "episodes=1000000", "seed=0,1", *launcher)
    wait_for(store, lambda kids: any(k.info.status == "RUNNING" for k in kids), proc)
    assert interrupt(proc, signum, to_group) == 128 + signum
    assert_all_ended_killed(store)
    assert any("ended KILLED" in line for line in (tmp_path / "stderr.txt").read_text().splitlines())


@pytest.mark.slow
def test_sigterm_to_a_joblib_sweep_kills_its_workers_and_a_rerun_resumes(tmp_path, store):
    # SIGTERM to the launching process only: its loky workers get no signal, it must stop them itself.
    # short and long jobs side by side: a short one is done while a long one still runs for seconds (seed 2
    # alone after two equal jobs left a window so short that a fast machine finished the sweep before it)
    sweep = [*ROLLOUT, "seed=0,1", "episodes=10,60", *JOBLIB]
    proc = start(tmp_path, *sweep)

    def some_done_some_running(kids):
        status = [k.info.status for k in kids]
        return "FINISHED" in status and "RUNNING" in status

    wait_for(store, some_done_some_running, proc)
    assert interrupt(proc, signal.SIGTERM, to_group=False) == 128 + signal.SIGTERM
    assert_all_ended_killed(store)
    (killed,) = store.parents()
    finished = {c.data.tags["config_key"]: c for c in store.children(killed) if c.info.status == "FINISHED"}

    rerun = subprocess.run(
        run_command(*sweep), cwd=ROOT, env=job_env(tmp_path), capture_output=True, text=True, timeout=600
    )
    assert rerun.returncode == 0, rerun.stderr
    (parent,) = [p for p in store.parents() if p.info.run_id != killed.info.run_id]
    children = store.children(parent)
    assert parent.info.status == "FINISHED" and len(children) == 4
    assert all(c.info.status == "FINISHED" and "rollout/mean_return" in c.data.metrics for c in children)
    reused = [c for c in children if "resumed_from" in c.data.tags]
    assert {c.data.tags["config_key"] for c in reused} == set(finished)  # the finished jobs are not redone
    for child in reused:
        source = finished[child.data.tags["config_key"]]
        assert child.data.tags["resumed_from"] == source.info.run_id
        assert child.data.metrics == source.data.metrics
    assert f"{len(reused)} reused" in rerun.stdout.splitlines()[-1]
