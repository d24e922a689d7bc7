"""The MLflow tracker: params, tags, buffered metrics, artifacts, and terminal statuses."""

from __future__ import annotations

import functools
import os
import signal
import subprocess
import time
from pathlib import Path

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
    assert tracking.flatten({"a": {"b": 1, "c": [1, 2]}, "d": None, "e": ["x", None]}) == {
        "a.b": "1",
        "a.c": "[1, 2]",
        "d": "None",
        "e": '["x", null]',  # a list as JSON, which json.loads reads back
    }


def test_memory_tracker_mirrors_the_interface():
    with pytest.raises(ValueError), tracking.MemoryTracker() as tr:
        tr.log_metrics({"a": 2.0}, step=1)
        raise ValueError
    assert tr.status == "FAILED" and tr.metrics == {"a": [(1, 2.0)]}


def test_open_store_creates_a_fresh_store_once_and_names_what_is_wrong(tmp_path, monkeypatch):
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
    (tmp_path / "touched.db").touch()  # an empty file is a new database to sqlite: created here
    store.open_store(f"sqlite:///{tmp_path / 'touched.db'}")
    assert (tmp_path / "touched.db").read_bytes()[:16] == b"SQLite format 3\x00"
    # a folder nothing can be created in; were it not checked, the store lock there would wait for ever
    monkeypatch.setattr(store, "FileLock", functools.partial(store.FileLock, timeout=5))
    with pytest.raises(
        store.StoreError, match=r"^tracking store sqlite:////proc/mlflow\.db: cannot write /proc/"
    ):
        store.open_store("sqlite:////proc/mlflow.db")


def test_end_children_ends_only_the_running_ones(uri, tmp_path, monkeypatch):
    monkeypatch.delenv(tracking.PARENT_ENV, raising=False)
    parent = tracking.start_parent(uri, "ends", "sweep", tmp_path, tags={})
    done = tracking.Tracker(uri, "ends", parent_run_id=parent.run_id)
    done.end()
    failed = tracking.Tracker(uri, "ends", parent_run_id=parent.run_id)
    failed.end("FAILED")  # a job that failed on its own stays FAILED
    left = tracking.Tracker(uri, "ends", parent_run_id=parent.run_id)  # as if its process had been killed
    assert store.end_children(uri, parent.run_id, "KILLED") == 1
    later = tracking.Tracker(uri, "ends", parent_run_id=parent.run_id)
    assert store.end_children(uri, parent.run_id, "FAILED") == 1  # a failed sweep's status
    parent.end("KILLED")
    client = MlflowClient(tracking_uri=uri)
    statuses = [client.get_run(r.run_id).info.status for r in (done, failed, left, later)]
    assert statuses == ["FINISHED", "FAILED", "KILLED", "FAILED"]


def test_a_run_ended_inside_its_block_keeps_its_status(uri, tmp_path):
    with tracking.Tracker(uri, "t", artifact_root=tmp_path) as tr:
        tr.end("KILLED")
    assert MlflowClient(tracking_uri=uri).get_run(tr.run_id).info.status == "KILLED"


def test_params_and_metrics_are_written_in_batches_a_tracking_server_accepts(uri, tmp_path, monkeypatch):
    """A server refuses a log_batch of more than 100 params or 1000 metrics (the sqlite store takes them)."""
    from mlflow.utils.validation import MAX_METRICS_PER_BATCH, MAX_PARAMS_TAGS_PER_BATCH

    tr = tracking.Tracker(uri, "t", artifact_root=tmp_path, flush_every=10_000)
    batches = []
    log_batch = tr.client.log_batch

    def counted(run_id, metrics=(), params=(), tags=()):
        batches.append((len(metrics), len(params), len(tags)))
        log_batch(run_id, metrics=metrics, params=params, tags=tags)

    monkeypatch.setattr(tr.client, "log_batch", counted)
    tr.log_params({f"k{i}": i for i in range(250)})
    tr.set_tags({f"t{i}": i for i in range(150)})
    for step in range(2500):
        tr.log_metrics({"m": float(step)}, step=step)
    tr.end()
    assert max(m for m, _, _ in batches) <= MAX_METRICS_PER_BATCH
    assert max(p + t for _, p, t in batches) <= MAX_PARAMS_TAGS_PER_BATCH
    client = MlflowClient(tracking_uri=uri)
    run = client.get_run(tr.run_id)
    assert len(run.data.params) == 250 and run.data.params["k249"] == "249" and run.data.tags["t149"] == "149"
    assert len(client.get_metric_history(tr.run_id, "m")) == 2500


def test_bytes_are_stored_under_their_artifact_path(uri, tmp_path):
    with tracking.Tracker(uri, "t", artifact_root=tmp_path) as tr:
        tr.log_bytes(b"\x00policy", "policy.pt")
        tr.log_bytes(b"\x01critic", "nets/critic.pt")
    client = MlflowClient(tracking_uri=uri)
    assert sorted(a.path for a in client.list_artifacts(tr.run_id)) == ["nets", "policy.pt"]
    for path, data in (("policy.pt", b"\x00policy"), ("nets/critic.pt", b"\x01critic")):
        assert Path(client.download_artifacts(tr.run_id, path, str(tmp_path))).read_bytes() == data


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
