"""The MLflow tracker: params, tags, buffered metrics, artifacts, and terminal statuses."""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
from mlflow.tracking import MlflowClient

from experiments.app import store, tracking


@pytest.fixture(scope="module")
def uri(tmp_path_factory):
    """One store for the module: creating an sqlite store runs MLflow's migrations (seconds)."""
    return f"sqlite:///{tmp_path_factory.mktemp('store') / 'mlflow.db'}"


def test_run_records_params_tags_metrics_and_artifacts(uri, tmp_path):
    with tracking.Tracker(uri, "t", artifact_root=tmp_path / "art", tags={"seed": 3}) as tr:
        tr.log_params({"env": {"alpha": 0.0015, "k_alpha": [1.0, 2.0]}, "p": 0.95})
        for step in range(2500):  # more than one log_batch
            tr.log_metrics({"explore/x": float(step)}, step=step)
        tr.log_text("a: 1\n", "config.yaml")
    client = MlflowClient(tracking_uri=uri)
    run = client.get_run(tr.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["env.alpha"] == "0.0015"
    assert run.data.params["env.k_alpha"] == "[1.0, 2.0]"
    assert run.data.tags["seed"] == "3"
    history = client.get_metric_history(tr.run_id, "explore/x")
    assert len(history) == 2500 and history[-1].step == 2499
    assert [a.path for a in client.list_artifacts(tr.run_id)] == ["config.yaml"]


def test_an_experiments_artifacts_go_beside_its_sqlite_store_unless_a_folder_is_named(tmp_path):
    uri = f"sqlite:///{tmp_path / 'elsewhere' / 'mlflow.db'}"
    (tmp_path / "elsewhere").mkdir()
    for name, root, where in (
        ("beside", None, tmp_path / "elsewhere" / "mlartifacts" / "beside"),
        ("named", tmp_path / "art", tmp_path / "art" / "named"),
    ):
        with tracking.Tracker(uri, name, artifact_root=root) as tr:
            tr.log_text("a: 1\n", "config.yaml")
        assert (where / tr.run_id / "artifacts" / "config.yaml").read_text() == "a: 1\n"
    assert store.artifact_root("http://127.0.0.1:5000", tmp_path) is None  # a server owns its artifacts


@pytest.mark.parametrize(("error", "status"), [(RuntimeError, "FAILED"), (KeyboardInterrupt, "KILLED")])
def test_a_run_that_raises_is_never_left_running(uri, tmp_path, error, status):
    with pytest.raises(error), tracking.Tracker(uri, "t", artifact_root=tmp_path) as tr:
        tr.log_metrics({"a": 1.0})
        raise error()
    run = MlflowClient(tracking_uri=uri).get_run(tr.run_id)
    assert run.info.status == status
    assert run.data.metrics["a"] == 1.0  # buffered metrics are flushed on failure too


def test_children_are_found_under_their_parent(uri, tmp_path, monkeypatch):
    monkeypatch.delenv(tracking.PARENT_ENV, raising=False)
    parent = tracking.start_parent(uri, "t", "sweep", tmp_path, tags={})
    assert tracking.os.environ[tracking.PARENT_ENV] == parent.run_id
    for name in ("seed=1", "seed=0", "seed=1"):
        with tracking.Tracker(uri, "t", run_name=name, parent_run_id=parent.run_id):
            pass
    with tracking.Tracker(uri, "t"):
        pass
    parent.end()
    monkeypatch.delenv(tracking.PARENT_ENV)
    kids = store.child_runs(uri, parent.run_id)
    assert len(kids) == 3 and all(k.info.status == "FINISHED" for k in kids)
    # by name, whatever order the jobs started in (a table sums its seeds in one order); equal names oldest first
    assert [k.info.run_name for k in kids] == ["seed=0", "seed=1", "seed=1"]
    assert kids[1].info.start_time <= kids[2].info.start_time


def test_uri_resolution_prefers_explicit_then_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert store.resolve_tracking_uri(None, tmp_path / "x.db") == f"sqlite:///{(tmp_path / 'x.db').resolve()}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert store.resolve_tracking_uri(None, "x.db") == "http://127.0.0.1:5000"
    assert store.resolve_tracking_uri("sqlite:///y.db", "x.db") == "sqlite:///y.db"


def test_flatten_nests_keys_and_stringifies():
    assert tracking.flatten({"a": {"b": 1, "c": [1, 2]}, "d": None}) == {
        "a.b": "1",
        "a.c": "[1, 2]",
        "d": "None",
    }


def test_memory_tracker_mirrors_the_interface():
    with pytest.raises(ValueError), tracking.MemoryTracker() as tr:
        tr.log_metrics({"a": 2.0}, step=1)
        raise ValueError
    assert tr.status == "FAILED" and tr.metrics == {"a": [(1, 2.0)]}


def test_open_store_creates_a_fresh_store_once_and_names_what_is_wrong(tmp_path):
    db = tmp_path / "fresh.db"
    store.open_store(f"sqlite:///{db}")
    assert db.exists() and db.read_bytes()[:16] == b"SQLite format 3\x00"
    assert store.sqlite_path(f"sqlite:///{db}") == db and store.sqlite_path("http://h:5000") is None
    store.open_store(f"sqlite:///{db}")  # an existing store opens as it is
    with pytest.raises(store.StoreError, match=r"directory .*/missing does not exist"):
        store.open_store(f"sqlite:///{tmp_path / 'missing' / 'x.db'}")
    assert not (tmp_path / "missing").exists()
    (tmp_path / "junk.db").write_text("not a database")
    with pytest.raises(store.StoreError, match=r"junk.db is not an SQLite database"):
        store.open_store(f"sqlite:///{tmp_path / 'junk.db'}")


def test_end_children_ends_only_the_running_ones(uri, tmp_path, monkeypatch):
    monkeypatch.delenv(tracking.PARENT_ENV, raising=False)
    parent = tracking.start_parent(uri, "ends", "sweep", tmp_path, tags={})
    done = tracking.Tracker(uri, "ends", parent_run_id=parent.run_id)
    done.end()
    left = tracking.Tracker(uri, "ends", parent_run_id=parent.run_id)  # as if its process had been killed
    assert store.end_children(uri, parent.run_id, "KILLED") == 1
    parent.end("KILLED")
    client = MlflowClient(tracking_uri=uri)
    assert client.get_run(done.run_id).info.status == "FINISHED"
    assert client.get_run(left.run_id).info.status == "KILLED"


def test_a_run_is_found_by_its_tags_and_copied_with_histories_and_artifacts(uri, tmp_path):
    with tracking.Tracker(uri, "copies", artifact_root=tmp_path, tags={"config_key": "k1"}) as source:
        for step in range(3):
            source.log_metrics({"a": step * 1.5, "b": -step}, step=step)
        source.log_text("x", "config.yaml")
        source.log_text("table", "tables/t.md")
    failed = tracking.Tracker(uri, "copies", artifact_root=tmp_path, tags={"config_key": "k1"})
    failed.end("FAILED")  # a run that did not finish is never reused
    assert store.find_run(uri, "copies", {"config_key": "k1"}).info.run_id == source.run_id
    assert store.find_run(uri, "copies", {"config_key": "k2"}) is None
    with tracking.Tracker(uri, "copies", artifact_root=tmp_path) as copy:
        copy.copy_from(source.run_id, skip=("config.yaml",))
    client = MlflowClient(tracking_uri=uri)
    for key in ("a", "b"):
        old, new = client.get_metric_history(source.run_id, key), client.get_metric_history(copy.run_id, key)
        assert [(m.step, m.value) for m in new] == [(m.step, m.value) for m in old]
    assert [a.path for a in client.list_artifacts(copy.run_id)] == ["tables"]
    assert [a.path for a in client.list_artifacts(copy.run_id, "tables")] == ["tables/t.md"]


def test_code_version_is_the_commit_plus_a_digest_of_uncommitted_changes(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "t.csv").write_text("1\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    sha, _ = tracking.git_commit(tmp_path)
    assert tracking.code_version(tmp_path) == sha
    (tmp_path / "results" / "t.csv").write_text("2\n")
    assert tracking.code_version(tmp_path, exclude=["results"]) == sha  # outputs are not code
    (tmp_path / "a.py").write_text("x = 2\n")
    changed = tracking.code_version(tmp_path, exclude=["results"])
    assert changed.startswith(f"{sha}+") and changed != tracking.code_version(tmp_path)
    (tmp_path / "a.py").write_text("x = 3\n")
    assert tracking.code_version(tmp_path, exclude=["results"]) not in (sha, changed)


def test_a_signal_waits_until_a_store_call_returns(uri, tmp_path, monkeypatch):
    # A SIGTERM inside a migration would leave the store half made, inside an SQLAlchemy session it would leave
    # the database locked for the writes that end the runs KILLED: it is delivered when the call returns.
    caught = []

    def signalled(result):
        def call(*_, **__):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
            caught.append(f"in the call, handled so far: {caught.count('handled')}")
            return result

        return call

    previous = signal.signal(signal.SIGTERM, lambda *_: caught.append("handled"))
    try:
        tracker = tracking.Tracker(uri, "held", artifact_root=tmp_path)
        monkeypatch.setattr(tracker.client, "log_batch", signalled(None))
        tracker.set_tags({"a": 1})
        monkeypatch.setattr(store, "MlflowClient", signalled("client"))
        assert store.open_client(f"sqlite:///{tmp_path / 'x.db'}") == "client"
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert caught == [
        "in the call, handled so far: 0",
        "handled",
        "in the call, handled so far: 1",
        "handled",
    ]
    tracker.end()
