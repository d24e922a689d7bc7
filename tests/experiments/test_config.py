"""Bad input fails before any work starts, with one line naming the key, the value and what is allowed."""

from __future__ import annotations

import pytest

from experiments.app.config import check_command_line, sweep_overrides
from experiments.errors import ConfigError


@pytest.mark.parametrize(
    ("overrides", "key", "allowed"),
    [
        (["p=1.5"], "p", "(0, 1)"),
        (["p=0"], "p", "(0, 1)"),
        (["zeta=-1"], "zeta", ">= 0"),
        (["lam=-0.1"], "lam", ">= 0"),
        (["episodes=0"], "episodes", ">= 1"),
        (["bound=chebyshev"], "bound", "cantelli, gaussian"),
        (["env=nope"], "env", "mountain_car, mountain_car_gym, pendulum"),
        (["explorer=greedy"], "explorer", "policy, qp_filter, qp_policy, random, ucb"),
        (["typo_key=1"], "typo_key", "no such config key"),
        (["env.alpah=3"], "env.alpah", "no such config key"),
        (["p=abc"], "p", "could not be converted"),
        (["zeta=0.1,-1"], "zeta", ">= 0"),  # every value of a sweep is checked
        (["explorer=random,nope"], "explorer", "unknown explorer"),
        (["+typo_key=1"], "typo_key", "no such config key"),  # Hydra's append bypasses the struct schema
        (["+tracking.foo=1"], "tracking.foo", "no such config key; tracking keys"),
        (["+paths.cache=x"], "paths.cache", "no such config key; paths keys"),
        (["+experiment=exp1", "+task.n_pair=5"], "task.n_pair", "no such task parameter"),
        (["tracking.experiment=''"], "tracking.experiment", "non-empty"),
        (["bound=gaussian", "p=0.3"], "p", "> 0.5"),
        (["bound=gaussian", "p=0.9,0.5"], "p", "> 0.5"),
        (["env.alpha=abc"], "env.alpha", "must be a number"),
        (["env.k_alpha=[a,b]"], "env.k_alpha", "must be a list of numbers"),
        (["+experiment=exp1_episodic", "task.on_infeasible=1"], "task.on_infeasible", "must be a string"),
    ],
)
def test_bad_values_name_the_key(overrides, key, allowed):
    with pytest.raises(ConfigError) as info:
        check_command_line(overrides)
    message = str(info.value)
    assert message.startswith(key) and allowed in message
    assert "\n" not in message


def test_good_overrides_compose_with_experiment_files():
    configs = check_command_line(["+experiment=exp1", "zeta=0.01,1"])
    assert [c.zeta for c in configs] == [0.01, 1.0]
    assert configs[0].task.name == "exp1" and configs[0].p == 0.95
    (cfg,) = check_command_line(["+experiment=exp1_p", "p=0.8"])
    assert cfg.p == 0.8 and cfg.zeta == 0.1
    (cfg,) = check_command_line(["env=pendulum", "explorer=qp_filter"])
    assert cfg.env._target_.endswith("PendulumEnv")
    (cfg,) = check_command_line(["env.alpha=3", "bound=gaussian", "p=0.6"])  # an int where a float is: fine
    assert cfg.env.alpha == 3 and cfg.p == 0.6
    (cfg,) = check_command_line(["+experiment=exp1_episodic", "task.patience=null", "env.k_alpha=[2,3]"])
    assert cfg.task.patience is None and list(cfg.env.k_alpha) == [2, 3]


def test_a_multirun_checks_the_experiment_files_sweep_too():
    seeds = "seed=0,1,2,3,4"
    assert sweep_overrides(["+experiment=exp1"]) == ["+experiment=exp1", "zeta=0.01,0.1,1,10", seeds]
    assert sweep_overrides(["+experiment=exp1", "zeta=0.5,2", "seed=0"]) == [
        "+experiment=exp1",
        "zeta=0.5,2",
        "seed=0",
    ]
    configs = check_command_line(sweep_overrides(["+experiment=exp1_episodic"]))
    explorers = [c.explorer._target_.rsplit(".", 1)[1] for c in configs]
    assert explorers[:3] == ["random_explorer", "ucb", "qp_filter"] and [c.seed for c in configs[3:]] == [
        1,
        2,
        3,
        4,
    ]
