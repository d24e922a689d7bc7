"""Building a run's objects from its config."""

from __future__ import annotations

import pytest

from experiments import runner
from experiments.config import check_command_line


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
