"""Building a run's objects from its config."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from experiments import runner
from experiments.config import ConfigError, check_command_line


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
        (["model.lr=-1"], "model: lr must be positive"),  # the constructor's own check
        (
            ["+model.colour=red"],
            "model: MatrixVariateGP.__init__() got an unexpected keyword argument 'colour'",
        ),
        (["model._target_=experiments.factories.nope"], "model: Error locating target"),
    ],
)
def test_a_bad_constructor_argument_is_one_config_line(overrides, message):
    (cfg,) = check_command_line(overrides)
    with pytest.raises(ConfigError) as info:
        runner.build(cfg)
    assert str(info.value).startswith(message) and "\n" not in str(info.value)


def test_fit_metrics_read_the_models_last_fit():
    (cfg,) = check_command_line(["model.iterations=3"])
    ctx = runner.build(cfg)
    assert runner.fit_metrics(ctx.model) == {}  # not fitted yet
    X = torch.tensor([[-0.5, 0.0], [-0.6, 0.01], [-0.7, -0.01]], dtype=torch.float64)
    U = torch.tensor([[0.5], [-0.5], [1.0]], dtype=torch.float64)
    ctx.model.fit(X, U, ctx.env.xdot(X, U))
    assert runner.fit_metrics(ctx.model) == {"model/fit_failed": 0.0, "model/stopped_early": 0.0}
    (cfg,) = check_command_line(["model=oracle"])
    assert runner.fit_metrics(runner.build(cfg).model) == {}
