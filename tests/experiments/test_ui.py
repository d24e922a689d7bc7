"""make ui and make ui-stop (experiments/ui.sh): the MLflow UI answers, and stopping it, by Ctrl-C or from another
terminal, leaves none of its processes behind (no huey_consumer either)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
from harness import ROOT, job_env

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def processes() -> dict[int, tuple[int, int, str]]:
    """pid -> (parent pid, process group, command line) of every live process (Linux /proc)."""
    out = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()  # state, ppid, pgrp, ...
            cmdline = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if fields[0] != "Z":
            out[int(stat.parent.name)] = (int(fields[1]), int(fields[2]), cmdline)
    return out


def started_by(pgid: int) -> set[int]:
    """The UI's processes: its process group and every descendant, also one in a session of its own (MLflow's
    huey_consumer job runners start one)."""
    table = processes()
    found = {pid for pid, (_, group, _) in table.items() if group == pgid}
    while True:
        more = {pid for pid, (parent, _, _) in table.items() if parent in found} - found
        if not more:
            return found
        found |= more


@pytest.fixture
def ui(tmp_path: Path, migrated_store: Path):
    """`make ui` on a store of its own in tmp_path, in a session of its own (as a terminal's foreground job);
    yields (make's process, the UI's process group) once the UI answers."""
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    port = free_port()
    make = subprocess.Popen(
        ["make", "-s", "ui", f"UI_PORT={port}"],
        cwd=ROOT,
        env=job_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    deadline = time.monotonic() + 240
    while True:
        assert make.poll() is None, make.stdout.read()
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as answer:
                if answer.status == 200:
                    break
        except OSError:
            assert time.monotonic() < deadline, "the MLflow UI did not answer"
            time.sleep(0.5)
    pgid = int((tmp_path / "mlflow-ui.pid").read_text())
    try:
        yield make, pgid
    finally:
        if make.poll() is None:
            os.killpg(make.pid, signal.SIGKILL)
        if any(group == pgid for _, group, _ in processes().values()):
            os.killpg(pgid, signal.SIGKILL)


def left_behind(pids: set[int]) -> list[str]:
    """The command lines of those of ``pids`` still alive a second after the stop."""
    time.sleep(1)
    table = processes()
    return [table[pid][2] for pid in pids if pid in table]


def test_ctrl_c_stops_the_ui_and_every_process_it_started(ui, tmp_path):
    make, pgid = ui
    pids = started_by(pgid)
    assert pgid in pids and not [
        cmd for pid, (_, _, cmd) in processes().items() if pid in pids and "huey" in cmd
    ]
    os.killpg(make.pid, signal.SIGINT)  # what Ctrl-C sends to the terminal's foreground job
    make.wait(timeout=60)
    assert left_behind(pids) == []
    assert not (tmp_path / "mlflow-ui.pid").exists()


def test_make_ui_stop_stops_a_ui_started_elsewhere(ui, tmp_path):
    make, pgid = ui
    pids = started_by(pgid)
    stop = subprocess.run(
        ["make", "-s", "ui-stop"], cwd=ROOT, env=job_env(tmp_path), capture_output=True, text=True, timeout=60
    )
    assert stop.returncode == 0 and stop.stdout.strip() == f"stopped the MLflow UI (process group {pgid})"
    make.wait(timeout=60)
    assert left_behind(pids) == []
    assert not (tmp_path / "mlflow-ui.pid").exists()
