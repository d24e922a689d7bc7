"""Scale-out: sweeps report to a tracking server (``mlflow server``, started here on a free localhost port,
sqlite backend and artifacts in tmp), from joblib workers and from submitit jobs (the code path of Slurm)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from harness import ROOT, Store, job_env, run_command

MLFLOW = str(Path(sys.executable).with_name("mlflow"))
# run.py in subprocesses; on one xdist worker, so that the module's tracking server starts once
pytestmark = [pytest.mark.e2e, pytest.mark.xdist_group("tracking_server")]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory, migrated_store):
    """A tracking server on an empty, already migrated sqlite backend, serving artifacts from its own directory
    (without MLflow's job executor, which these runs never use)."""
    root = tmp_path_factory.mktemp("server")
    shutil.copyfile(migrated_store, root / "server.db")
    port = free_port()
    uri = f"http://127.0.0.1:{port}"
    log = (root / "server.log").open("w")
    backend, art = f"sqlite:///{root / 'server.db'}", str(root / "art")
    command = [MLFLOW, "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    proc = subprocess.Popen(
        [*command, "--backend-store-uri", backend, "--artifacts-destination", art],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        env={**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"},
    )
    try:
        deadline = time.monotonic() + 180
        while True:
            assert proc.poll() is None, (root / "server.log").read_text()[-3000:]
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2) as answer:
                    if answer.status == 200:
                        break
            except OSError:
                assert time.monotonic() < deadline, "the tracking server did not start"
                time.sleep(0.5)
        yield Store(uri), root / "art"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the test's own throw-away server (a graceful stop takes ~20 s)
        proc.wait(timeout=30)


def sweep(tmp_path: Path, uri: str, *args: str) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(
        run_command("-m", f"tracking.uri={uri}", *args),
        cwd=ROOT,
        env=job_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def parent_of(store: Store, experiment: str):
    client = store.client()
    (parent,) = [
        r
        for r in client.search_runs([client.get_experiment_by_name(experiment).experiment_id])
        if "mlflow.parentRunId" not in r.data.tags
    ]
    return parent


@pytest.mark.slow
def test_a_joblib_sweep_reports_to_a_tracking_server(tmp_path, server):
    store, artifacts = server
    tiny = ["task.n_pairs=60", "task.n_init=30"]
    sweep(
        tmp_path,
        store.uri,
        "+experiment=exp1",
        "zeta=0.1,1",
        "seed=0",
        *tiny,
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
    )
    parent = parent_of(store, "exp1")
    children = store.children(parent)
    assert parent.info.status == "FINISHED" and len(children) == 2
    client = store.client()
    assert {"table4_3.csv", "table4_3.md"} <= {a.path for a in client.list_artifacts(parent.info.run_id)}
    for child in children:
        assert child.info.status == "FINISHED" and child.data.params["tracking.uri"] == store.uri
        assert "next/pct/admit_safe" in child.data.metrics and "model/rmse" in child.data.metrics
        assert {"config.yaml", "pairs.csv", "pairs.png"} <= {
            a.path for a in client.list_artifacts(child.info.run_id)
        }
    assert (artifacts / parent.info.experiment_id / parent.info.run_id / "artifacts" / "table4_3.md").exists()
    assert (
        not (tmp_path / "mlflow.db").exists() and not (tmp_path / "mlartifacts").exists()
    )  # all on the server


@pytest.mark.slow
def test_a_submitit_sweep_reports_to_the_same_server(tmp_path, server):
    store, _ = server
    args = ["env=pendulum", "explorer=random", "episodes=1", "horizon=20", "seed=0,1"]
    sweep(tmp_path, store.uri, *args, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10")
    parent = parent_of(store, "rollout")
    children = store.children(parent)
    assert parent.info.status == "FINISHED" and parent.info.run_name == " ".join(args)
    assert sorted(c.info.run_name for c in children) == ["seed=0", "seed=1"]
    assert all(c.info.status == "FINISHED" and "rollout/mean_return" in c.data.metrics for c in children)
    assert list((tmp_path / "multirun").glob("*/*/.submitit/*/*_result.pkl"))  # the jobs ran under submitit
