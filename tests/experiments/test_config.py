"""Bad input fails before any work starts, with one line naming the key, the value and what is allowed."""

from __future__ import annotations

import dataclasses
import enum
import shutil

import pytest
from omegaconf import OmegaConf

from experiments.app import config
from experiments.app.config import check_command_line, sweep_overrides
from experiments.app.schema import group_options
from experiments.errors import ConfigError


@pytest.mark.parametrize(
    ("overrides", "key", "allowed"),
    [
        (["p=1.5"], "p", "(0, 1)"),
        (["p=0"], "p", "(0, 1)"),
        (["p=1"], "p", "(0, 1)"),  # p = 1: the bound's factor is infinite
        (["zeta=-1"], "zeta", ">= 0"),
        (["zeta=inf"], "zeta", "finite"),
        (["lam=-0.1"], "lam", ">= 0"),
        (["lam=nan"], "lam", "finite"),
        (["episodes=0"], "episodes", ">= 1"),
        (["horizon=0"], "horizon", ">= 1"),
        (["seed=-1"], "seed", ">= 0"),
        (["bound=chebyshev"], "bound", "cantelli, gaussian"),
        (["env=nope"], "env", f"allowed: {', '.join(group_options('env'))}"),  # every conf/env file
        (["explorer=greedy"], "explorer", "policy, qp_filter, qp_policy, random, ucb"),
        (["typo_key=1"], "typo_key", "no such config key"),
        (["env.alpah=3"], "env.alpah", "no such config key; env keys: alpha, beta,"),
        (
            ["+experiment=exp3_cma", "optimizer.popsiz=10"],
            "optimizer.popsiz",
            "optimizer keys: policy, constraint, popsize,",
        ),
        (
            ["+experiment=exp2", "optimizer.policy.n_feature=3"],
            "optimizer.policy.n_feature",
            "policy keys: low, high,",
        ),
        (["p=abc"], "p", "must be a number"),
        (["zeta=0.1,-1"], "zeta", ">= 0"),  # every value of a sweep is checked
        (["explorer=random,nope"], "explorer", "unknown explorer"),
        (["+typo_key=1"], "typo_key", "no such config key"),  # Hydra's append bypasses the struct schema
        (["+tracking.foo=1"], "tracking.foo", "no such config key; tracking keys"),
        (["+paths.cache=x"], "paths.cache", "no such config key; paths keys"),
        (["+experiment=exp1", "+task.n_pair=5"], "task.n_pair", "no such config key; task keys: name,"),
        (["+experiment=exp1", "task.n_pair=5"], "task.n_pair", "no such config key; task keys: name,"),
        (["+experiment=exp1", "task.start_low=[a,b]"], "task.start_low", "must be a list of numbers"),
        (["+experiment=exp1", "task.safe_starts=maybe"], "task.safe_starts", "must be true or false"),
        (["+experiment=exp2", "task.shield=maybe"], "task.shield", "allowed: none, qp_filter"),
        (["+experiment=exp2", "task.patience=abc"], "task.patience", "must be null or an integer"),
        (
            ["+experiment=nope"],
            "experiment",
            f"unknown experiment; allowed: {', '.join(group_options('experiment'))}",
        ),
        (["p=[1"], "overrides", "not a Hydra override"),
        (["tracking.experiment=''"], "tracking.experiment", "non-empty"),
        (["bound=gaussian", "p=0.3"], "p", "> 0.5"),
        (["bound=gaussian", "p=0.9,0.5"], "p", "> 0.5"),
        (["+experiment=exp1_episodic", "task.on_infeasible=1"], "task.on_infeasible", "allowed: skip, apply"),
    ],
)
def test_bad_values_name_the_key(overrides, key, allowed):
    with pytest.raises(ConfigError) as info:
        check_command_line(overrides)
    message = str(info.value)
    assert message.startswith(key) and allowed in message
    assert "\n" not in message


def test_the_knobs_bounds_that_are_in_range_are_accepted():
    """ζ = 0 and λ = 0 are allowed (ζ ≥ 0, λ ≥ 0), as are one episode of one step, seed 0 and p just below 1."""
    (cfg,) = check_command_line(["zeta=0", "lam=0", "episodes=1", "horizon=1", "seed=0", "p=0.999"])
    assert (cfg.zeta, cfg.lam, cfg.episodes, cfg.horizon, cfg.seed, cfg.p) == (0.0, 0.0, 1, 1, 0, 0.999)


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
    jobs = [(c.explorer._target_.rsplit(".", 1)[1], c.seed) for c in configs]  # every job Hydra will launch
    explorers = ["random_explorer", "ucb", "qp_filter"]
    assert jobs == [(e, seed) for e in explorers for seed in range(5)]


def test_the_schemas_choices_are_the_librarys():
    from experiments.app.schema import Bound
    from experiments.tasks.params import OnInfeasible, RolloutMode, RolloutStarts
    from safelearn.agents.sources import STARTS
    from safelearn.loop import ON_INFEASIBLE
    from safelearn.models.rollout import MODES
    from safelearn.safety import BOUNDS

    for choice, choices in (
        (Bound, BOUNDS),
        (OnInfeasible, ON_INFEASIBLE),
        (RolloutMode, MODES),
        (RolloutStarts, STARTS),
    ):
        assert [m.value for m in choice] == list(choices) and all(m.name == m.value for m in choice)


@pytest.mark.parametrize("task", group_options("task"))
def test_every_task_file_has_a_schema_that_types_exactly_its_keys(task):
    """Each conf/task file composes against its schema with every key set (none missing, none unknown), and its
    choices arrive as the schema's enum members, equal to the strings the library compares with."""
    from experiments.app.schema import task_schema

    (cfg,) = check_command_line([f"task={task}"])
    schema = task_schema(task)
    assert OmegaConf.get_type(cfg.task) is schema
    assert set(cfg.task) == {f.name for f in dataclasses.fields(schema)}
    for key in cfg.task:
        value = cfg.task[key]
        if isinstance(value, enum.Enum):
            assert value == value.value and str(value) == value.value


@pytest.mark.parametrize("experiment", group_options("experiment"))
def test_every_experiment_file_files_its_runs_under_its_own_mlflow_experiment(experiment):
    """exp3_cma's runs are not filed under exp3 (its task's name): each file names its own MLflow experiment."""
    (cfg,) = check_command_line([f"+experiment={experiment}"])
    assert cfg.tracking.experiment == experiment, f"conf/experiment/{experiment}.yaml: tracking.experiment"
    (cfg,) = check_command_line([f"+experiment={experiment}", "tracking.experiment=mine"])
    assert cfg.tracking.experiment == "mine"


def test_a_config_file_that_is_not_yaml_is_refused_with_its_file_and_line(tmp_path, monkeypatch):
    conf = tmp_path / "conf"
    shutil.copytree(config.CONF_DIR, conf)
    good = (conf / "env" / "pendulum.yaml").read_text()
    (conf / "env" / "broken.yaml").write_text(good + "trajectory_label: {label: theta [rad]}\n")
    monkeypatch.setattr(config, "CONF_DIR", conf)
    lines = good.count("\n") + 1
    with pytest.raises(
        ConfigError, match=rf"broken\.yaml, line {lines}, column \d+: not valid YAML \("
    ) as caught:
        check_command_line(["env=broken"], typed=False)
    assert "\n" not in str(caught.value)
    check_command_line(["env=pendulum"], typed=False)  # the copied tree itself composes


ENVS = ", ".join(group_options("env"))
TOP_LEVEL = (
    "seed, p, zeta, lam, episodes, horizon, bound, env, model, explorer, optimizer, task, tracking, paths"
)


@pytest.mark.parametrize(
    ("overrides", "line"),
    [
        (["horizon=0"], "horizon=0: must be null or an integer >= 1"),  # null is allowed: the env's own limit
        (["tracking.experiment=' '"], "tracking.experiment=' ': must be a non-empty name"),  # blank is empty
        (["typo_key=1"], f"typo_key=1: no such config key; top-level keys: {TOP_LEVEL}"),
        (["~env"], f"env=None: needs a config with _target_; allowed: {ENVS}"),
        # a list's value as written, not the element OmegaConf tripped over
        (["+experiment=exp1", "task.start_low=[a,b]"], "task.start_low=[a,b]: must be a list of numbers"),
        (
            ["+experiment=exp1", "task.n_init=${nope}"],
            "task.n_init: its interpolation does not resolve (Interpolation key 'nope' not found)",
        ),
    ],
)
def test_a_refusal_is_exactly_the_key_the_value_and_what_is_allowed(overrides, line):
    with pytest.raises(ConfigError) as info:
        check_command_line(overrides)
    assert str(info.value) == line


@pytest.mark.parametrize("typed", [False, True])
def test_a_top_level_interpolation_that_does_not_resolve_is_one_line_not_a_traceback(typed):
    """The key check reads the top level unresolved: the interpolation is named by the resolution check."""
    with pytest.raises(ConfigError) as info:
        check_command_line(["zeta=${nope}"], typed=typed)
    assert str(info.value) == "zeta: its interpolation does not resolve (Interpolation key 'nope' not found)"
    with pytest.raises(ConfigError) as info:
        check_command_line(["+typo_key=${nope}"], typed=typed)
    assert str(info.value) == f"typo_key=${{nope}}: no such config key; top-level keys: {TOP_LEVEL}"


def test_a_system_node_without_a_target_is_refused_naming_the_systems():
    with pytest.raises(ConfigError) as info:
        check_command_line(["~env._target_"], typed=False)
    message = str(info.value)
    assert message.startswith("env=") and message.endswith(f": needs a config with _target_; allowed: {ENVS}")


def test_a_system_yaml_without_the_geometry_a_task_reads_is_refused_with_every_missing_key(
    tmp_path, monkeypatch
):
    """A new system's YAML lacking keys of its ``geometry:`` node that the task interpolates: one line naming each
    of them, in the task's order; a key the YAML leaves ``???`` is named too."""
    conf = tmp_path / "conf"
    shutil.copytree(config.CONF_DIR, conf)
    pendulum = (conf / "env" / "pendulum.yaml").read_text()
    lacking = "\n".join(
        ln for ln in pendulum.splitlines() if not ln.lstrip().startswith(("segment:", "hold:"))
    )
    (conf / "env" / "lacking.yaml").write_text(lacking + "\n")
    (conf / "env" / "unset.yaml").write_text(pendulum.replace("mass: 1.0", "mass: ???"))
    monkeypatch.setattr(config, "CONF_DIR", conf)
    with pytest.raises(ConfigError) as info:
        check_command_line(["+experiment=exp1", "env=lacking"], typed=False)
    assert str(info.value) == (
        "env=PendulumEnv: task exp1 needs env.geometry.pairs.segment, env.geometry.pairs.hold, which this "
        "system's conf/env YAML does not define (add them under `geometry:`)"
    )
    with pytest.raises(ConfigError) as info:
        check_command_line(["env=unset"], typed=False)
    assert str(info.value) == "env.mass: has no value (its YAML file must set it)"


def test_a_runs_name_is_its_command_line_without_where_it_is_stored():
    overrides = [
        "+experiment=exp1",
        "model=oracle",
        "zeta=0.01,0.1",
        "seed=0,1",
        "tracking.uri=sqlite:///x.db",
        "+tracking.run_name=mine",
        "paths.root=/tmp/x",
        "hydra/launcher=joblib",
        "hydra.launcher.n_jobs=2",
    ]
    assert config.describe_overrides(overrides) == "exp1 model=oracle zeta=0.01,0.1 seed=0,1"
    assert config.swept_keys(overrides) == ["zeta", "seed"]
    assert config.describe_overrides(overrides, ["zeta", "seed"]) == "zeta=0.01,0.1 seed=0,1"
    assert config.describe_overrides(["zeta=0.1", "seed=0"], []) == ""  # a sweep of one job: no swept key


AFFINE = "{_target_:safelearn.agents.affine.affine_policy,_partial_:true,reference:[0.45,0.0]}"


def test_a_dict_that_would_merge_a_new_key_into_a_policy_names_the_key_and_how_to_replace_the_node():
    """A dict override merges into the existing node, so another policy class's arguments are unknown keys there:
    the refusal names the key it wrote, the override it came in, and the replacement that works (which then
    builds the other class); a typo in a system's own keys gets no such advice."""
    with pytest.raises(ConfigError) as info:
        check_command_line(["+experiment=exp3_cma", f"env.geometry.policy={AFFINE}"])
    message = str(info.value)
    assert message.startswith(
        "env.geometry.policy.reference: no such config key (written in env.geometry.policy="
    )
    assert message.endswith(
        "; to replace the node: '~env.geometry.policy' '+env.geometry.policy={_target_: ..., ...}'"
    )
    (cfg,) = check_command_line(
        ["+experiment=exp3_cma", "~env.geometry.policy", f"+env.geometry.policy={AFFINE}"]
    )
    from experiments.app import runner
    from safelearn.agents.affine import AffineActor

    assert isinstance(runner.build(cfg).optimizer.policy, AffineActor)
    with pytest.raises(ConfigError) as info:
        check_command_line(["env.dampin=3"])
    assert "replace" not in str(info.value) and str(info.value).startswith(
        "env.dampin=3: no such config key;"
    )
