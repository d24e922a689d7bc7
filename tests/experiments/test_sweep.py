"""The parent run of a multirun (`experiments.app.sweep.launch`) in this process, with a stand-in for Hydra's
main that starts the jobs' child runs: what the parent records, and that no run is left RUNNING when the sweep
fails or is interrupted."""

from __future__ import annotations

import os

import pytest

from experiments.app import runner, sweep, tracking
from experiments.app import store as tracking_store
from experiments.app.config import check_command_line

OVERRIDES = ["+experiment=exp1", "zeta=0.1,1", "seed=0", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]
# what run.py passes as the command: the command line without its launcher settings
COMMAND = "+experiment=exp1 zeta=0.1,1 seed=0"


@pytest.fixture
def configs(store, monkeypatch):
    """The jobs' configs, their store the `store` fixture's (SAFELEARN_ROOT=tmp_path); the task's assemble step
    is left out (it would build its tables from the jobs' metrics): the parent's children are returned as the
    runner returns them."""
    monkeypatch.setenv("SAFELEARN_ROOT", str(store.path.parent))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    for key in (tracking.PARENT_ENV, runner.SWEPT_ENV):
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setattr(
        runner, "assemble", lambda cfg, parent: tracking_store.child_runs(parent.uri, parent.run_id)
    )
    return check_command_line(OVERRIDES)


def jobs(uri: str, ends: list[str | None], seen: dict[str, str | None], error: BaseException | None = None):
    """Hydra's main as the launcher runs it: one child run per job under the parent the environment names,
    ended with its status (None: left RUNNING, as a killed worker leaves it), then ``error`` raised."""

    def main() -> None:
        seen.update({key: os.environ.get(key) for key in (tracking.PARENT_ENV, runner.SWEPT_ENV)})
        for i, status in enumerate(ends):
            child = tracking.Tracker(
                uri, "exp1", run_name=f"zeta={i}", parent_run_id=os.environ[tracking.PARENT_ENV]
            )
            if status is not None:
                child.end(status)
        if error is not None:
            raise error

    return main


def test_a_sweeps_parent_is_named_and_tagged_by_its_command_and_ends_finished(store, configs, capsys):
    seen: dict[str, str | None] = {}
    sweep.launch(jobs(store.uri, ["FINISHED", "FINISHED"], seen), configs, OVERRIDES, COMMAND)
    (parent,) = store.parents()
    assert seen == {tracking.PARENT_ENV: parent.info.run_id, runner.SWEPT_ENV: "zeta"}
    assert tracking.PARENT_ENV not in os.environ and runner.SWEPT_ENV not in os.environ
    assert parent.info.status == "FINISHED" and parent.info.run_name == "exp1 zeta=0.1,1 seed=0"
    tags = parent.data.tags
    assert (tags["experiment_file"], tags["sweep"]) == ("exp1", "zeta=0.1,1")  # what the report selects by
    assert (tags["env"], tags["model"], tags["seed"], tags["task"]) == ("MountainCarEnv", "mvgp", "0", "exp1")
    assert parent.data.params == {"command": COMMAND, "overrides": " ".join(OVERRIDES)}
    assert capsys.readouterr().out.splitlines()[-1] == (
        f"sweep {parent.info.run_id} (exp1 zeta=0.1,1 seed=0) FINISHED: 2 job run(s), 0 reused | no table (the "
        f"task assembles none) | store {store.uri}, experiment exp1"
    )


@pytest.mark.parametrize(
    ("error", "status"), [(SystemExit(1), "FAILED"), (KeyboardInterrupt("SIGTERM"), "KILLED")]
)
def test_a_sweep_that_fails_or_is_interrupted_leaves_no_run_running(store, configs, capsys, error, status):
    """Hydra's main exits 1 when a job failed; a signal raises in the launcher. The jobs a dead worker left
    RUNNING end with the parent's status, a finished one stays FINISHED, and the error reaches run.py."""
    with pytest.raises(type(error)):
        sweep.launch(jobs(store.uri, ["FINISHED", None], {}, error), configs, OVERRIDES, COMMAND)
    (parent,) = store.parents()
    assert parent.info.status == status
    assert sorted(c.info.status for c in store.children(parent)) == sorted(["FINISHED", status])
    assert tracking.PARENT_ENV not in os.environ and runner.SWEPT_ENV not in os.environ
    stderr = capsys.readouterr().err
    if status == "KILLED":
        assert stderr.splitlines()[-1] == (
            f"sweep {parent.info.run_id} interrupted by SIGTERM: it and 1 unfinished job run(s) ended KILLED; "
            "the same command resumes it (finished jobs are reused)"
        )
    else:
        assert "interrupted" not in stderr
