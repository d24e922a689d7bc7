"""Building a run's objects from its config."""

from __future__ import annotations

import signal
from collections.abc import Sequence

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from experiments.app import runner, store, tracking
from experiments.app.config import check_command_line
from experiments.errors import ConfigError
from experiments.tasks.context import fit_metrics
from safelearn.envs import SYSTEMS


@pytest.mark.parametrize(
    ("env", "steps"), [(name, cls.max_episode_steps) for name, cls in sorted(SYSTEMS.items())]
)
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


def damped(damping: float = 0.1, gains: Sequence[float] = (1.0, 2.0), label: str | None = None) -> float:
    """A new system's constructor without argument checks of its own: float() and len() refuse a wrong type."""
    return float(damping) * sum(float(g) for g in gains) + len(label or "")


@pytest.mark.parametrize(
    ("args", "line"),
    [
        (
            {"damping": "abc"},
            "env.damping=abc: must be a number (damped: could not convert string to float: 'abc')",
        ),
        ({"gains": ["a", 2.0]}, "env.gains=['a', 2.0]: must be a list of numbers (damped: could not convert"),
        ({"label": 3}, "env.label=3: must be null or a string (damped: object of type 'int' has no len())"),
    ],
)
def test_a_value_of_the_wrong_type_that_a_constructor_trips_over_is_one_config_line(args, line):
    node = OmegaConf.create({"_target_": f"{__name__}.damped", **args})
    with pytest.raises(ConfigError) as info:
        runner.construct("env", node)
    assert str(info.value).startswith(line) and "\n" not in str(info.value)
    assert runner.construct("env", OmegaConf.create({"_target_": f"{__name__}.damped", "damping": 2})) == 6.0


def test_a_target_whose_module_fails_to_import_is_refused_with_that_modules_error(tmp_path, monkeypatch):
    (tmp_path / "broken_system.py").write_text(
        "import math\n\nraise TypeError('missing max_episode_steps')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    node = OmegaConf.create({"_target_": "broken_system.SlopeEnv"})
    with pytest.raises(ConfigError) as info:
        runner.construct("env", node)
    assert str(info.value) == (
        "env._target_=broken_system.SlopeEnv: cannot be imported (TypeError: missing max_episode_steps)"
    )


def test_the_closing_line_leads_with_safe_success_and_unsafe_visits():
    from experiments.tasks import safe_rl_summary as s

    summary = {
        s.EVAL_RETURN: 93.5,
        s.EVAL_WORST_RETURN: 90.0,
        s.EVAL_GOAL: 1.0,
        s.EVAL_SUCCESS: 1.0,
        s.EVAL_SAFE_SUCCESS: 0.0,
        s.EVAL_MIN_H: -0.2,
        s.EVAL_UNSAFE_VISITS: 310.0,
        s.EVAL_UNSAFE_STARTS: 21.0,
        s.EVAL_STARTS: 21.0,
        s.POLICY_UNSAFE_VISITS: 12.0,
        s.EXPLORE_UNSAFE_VISITS: 0.0,
        s.TRUE_STEPS: 5000.0,
        s.SHIELDED_EVAL_SUCCESS: 1.0,
        s.SHIELDED_EVAL_SAFE_SUCCESS: 1.0,
        s.SHIELDED_EVAL_UNSAFE_VISITS: 0.0,
    }
    line = runner.headline({"eval/return": 1.0, **summary}, "summary/eval_return")
    keys = [item.split("=")[0] for item in line.split(", ")]
    assert keys[:2] == [s.EVAL_SAFE_SUCCESS, s.SHIELDED_EVAL_SAFE_SUCCESS]
    assert line.startswith("summary/eval_safe_success=0, ") and "summary/eval_unsafe_starts=21" in line
    assert keys.index(s.EVAL_RETURN) > keys.index(s.EXPLORE_UNSAFE_VISITS)  # the objective after safety
    for key in keys:  # a success never without its safe success before it
        if key.endswith("/eval_success") or key.endswith("_eval_success"):
            assert keys.index(key.replace("eval_success", "eval_safe_success")) < keys.index(key)
    table = {"next/pct/reject_unsafe": 48.0, "next/pct/admit_safe": 40.0, "next/pct/admit_unsafe": 2.0}
    assert runner.headline(table, "next/pct/admit_safe").startswith(
        "next/pct/admit_unsafe=2, next/pct/admit_safe"
    )
    rollout = {"rollout/mean_return": -3.0, "rollout/mean_goal": 0.0, "rollout/mean_unsafe_visits": 4.0}
    assert runner.headline(rollout, None).startswith("rollout/mean_unsafe_visits=4, ")


def test_the_closing_line_shows_nine_metrics_the_successes_right_after_safety_and_the_objective():
    """Of nine shown: the safe success and the unsafe visits, the objective, then the success ahead of the other
    metrics (dict order among those), and no more than nine."""
    metrics = {f"summary/other_{i}": float(i) for i in range(8)}
    metrics |= {"summary/eval_return": 5.0, "summary/eval_success": 1.0}
    metrics |= {"summary/eval_safe_success": 0.0, "summary/eval_unsafe_visits": 3.0}
    line = runner.headline(metrics, "summary/eval_return")
    assert [item.split("=")[0] for item in line.split(", ")] == [
        "summary/eval_safe_success",
        "summary/eval_unsafe_visits",
        "summary/eval_return",
        "summary/eval_success",
        *(f"summary/other_{i}" for i in range(5)),
    ]


def test_without_an_objective_the_closing_line_shows_the_summary_metrics():
    """A run's ``summary/*`` metrics stand for it: the per-step ones beside them are left out, the unsafe visits
    first."""
    metrics = {"eval/unsafe_visits": 2.0, "summary/return": 3.0, "summary/unsafe_visits": 1.0}
    assert runner.headline(metrics, None) == "summary/unsafe_visits=1, summary/return=3"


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
