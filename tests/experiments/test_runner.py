"""Building a run's objects from its config."""

from __future__ import annotations

import signal

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from experiments.app import runner, store, tracking
from experiments.app.config import check_command_line
from experiments.errors import ConfigError
from experiments.tasks.context import fit_metrics


@pytest.mark.parametrize(("env", "steps"), [("mountain_car", 999), ("pendulum", 200)])
def test_horizon_null_means_the_environments_own_limit(env, steps):
    (cfg,) = check_command_line([f"env={env}"])
    assert runner.build(cfg).horizon == steps
    (cfg,) = check_command_line([f"env={env}", "horizon=7"])
    assert runner.build(cfg).horizon == 7


def test_tags_name_the_run_kind():
    (cfg,) = check_command_line(["+experiment=exp1", "model=oracle"])
    tags = runner.run_tags(cfg)
    assert tags == {
        "seed": 0,
        "task": "exp1",
        "env": "MountainCarEnv",
        "model": "oracle",
        "explorer": "random_explorer",
    }


def deep_value_error(env: object) -> None:
    """A bug: a ValueError deep inside numpy, not an argument check."""
    np.broadcast_to(np.zeros(3), (4,))


def attribute_error(env: object) -> None:
    """A bug: an AttributeError in a constructor."""
    return env.no_such_attribute  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("target", "error"), [("deep_value_error", ValueError), ("attribute_error", AttributeError)]
)
def test_a_bug_in_a_constructor_is_a_traceback_not_a_config_error(target, error):
    node = OmegaConf.create({"_target_": f"{__name__}.{target}"})
    with pytest.raises(error) as info:
        runner.construct("model", node, env=None)
    assert not isinstance(info.value, ConfigError)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["+model.lr=-1"], "model: lr must be positive"),  # the constructor's own check
        (
            ["+model.colour=red"],
            "model.colour=red: no such argument of mvgp; allowed: prior_mean, iterations,",
        ),
        (
            ["+optimizer.policy.colour=red"],
            "optimizer.policy.colour=red: no such argument of rbf_policy; allowed:",
        ),
        (
            ["model._target_=experiments.app.factories.nope"],
            "model._target_=experiments.app.factories.nope: cannot be",
        ),
    ],
)
def test_a_bad_constructor_argument_is_one_config_line(overrides, message):
    (cfg,) = check_command_line(["+experiment=exp3", *overrides])
    with pytest.raises(ConfigError) as info:
        runner.build(cfg)
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def test_fit_metrics_read_the_models_last_fit():
    (cfg,) = check_command_line([])
    ctx = runner.build(cfg)
    empty = {"model/num_points": 0.0, "model/num_dropped": 0.0}
    assert fit_metrics(ctx.model) == empty  # not fitted yet
    X = torch.tensor([[-0.5, 0.0], [-0.6, 0.01], [-0.7, -0.01]], dtype=torch.float64)
    U = torch.tensor([[0.5], [-0.5], [1.0]], dtype=torch.float64)
    ctx.model.fit(X, U, ctx.env.xdot(X, U))
    metrics = fit_metrics(ctx.model)
    assert metrics.pop("model/fit_seconds") > 0 and metrics.pop("model/fit_iterations") >= 1
    assert metrics == {
        "model/num_points": 3.0,
        "model/num_dropped": 0.0,
        "model/fit_failed": 0.0,
        "model/stopped_early": 0.0,
        "model/converged": 1.0,
    }
    (cfg,) = check_command_line(["model=oracle"])
    assert fit_metrics(runner.build(cfg).model) == empty


def test_a_sweep_job_reuses_a_finished_run_of_its_config_unless_told_not_to(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SAFELEARN_ROOT", str(tmp_path))
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    store.open_store(uri)
    overrides = ["env=pendulum", "explorer=random", "episodes=1", "horizon=5"]
    try:
        (cfg,) = check_command_line(overrides)
        runner.run(cfg)  # a single run: computed
        parent = tracking.start_parent(uri, "rollout", "sweep", tmp_path / "art", tags={})
        runner.run(cfg)  # a job of a sweep: reused
        (cfg,) = check_command_line([*overrides, "tracking.resume=false"])
        runner.run(cfg)  # opted out: computed again
        (cfg,) = check_command_line([*overrides, "seed=1"])
        runner.run(cfg)  # another config: computed
        parent.end()
    finally:
        monkeypatch.delenv(tracking.PARENT_ENV, raising=False)
        for signum, handler in handlers.items():
            signal.signal(signum, handler)
    first, *children = sorted(store.iter_runs(uri, "rollout"), key=lambda r: r.info.start_time)
    children = [c for c in children if c.info.run_id != parent.run_id]
    assert [c.data.tags.get("resumed_from") for c in children] == [first.info.run_id, None, None]
    assert (
        children[0].data.tags["config_key"]
        == children[1].data.tags["config_key"]
        == first.data.tags["config_key"]
    )
    assert children[2].data.tags["config_key"] != first.data.tags["config_key"]
    assert children[0].data.metrics == first.data.metrics
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("run ")]
    assert len(lines) == 4 and f"reused {first.info.run_id}" in lines[1]
