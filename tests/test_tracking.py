"""The MLflow tracker: params, tags, buffered metrics, artifacts, and terminal statuses."""

from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient

from safelearn import tracking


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
    for _ in range(2):
        with tracking.Tracker(uri, "t", parent_run_id=parent.run_id):
            pass
    with tracking.Tracker(uri, "t"):
        pass
    parent.end()
    monkeypatch.delenv(tracking.PARENT_ENV)
    kids = tracking.child_runs(uri, parent.run_id)
    assert len(kids) == 2 and all(k.info.status == "FINISHED" for k in kids)


def test_uri_resolution_prefers_explicit_then_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    assert (
        tracking.resolve_tracking_uri(None, tmp_path / "x.db") == f"sqlite:///{(tmp_path / 'x.db').resolve()}"
    )
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:5000")
    assert tracking.resolve_tracking_uri(None, "x.db") == "http://127.0.0.1:5000"
    assert tracking.resolve_tracking_uri("sqlite:///y.db", "x.db") == "sqlite:///y.db"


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
