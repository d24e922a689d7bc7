"""The shared Algorithm-3 loop's bookkeeping, recomputed independently: true-system steps and unsafe states from
the env itself, the first (safe) success from the logged episodes, the shield's repairs from the filter, and
the switches (source, rollout mode, system settings) reaching what they configure. The first success and the
first safe success are told apart (a success through the unsafe set first), and a return-judged system (the
pendulum, no goal state) gets its first safe success."""

from __future__ import annotations

import io
import math
import re
import warnings
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import torch

from experiments.app import runner
from experiments.app.config import check_command_line
from experiments.app.schema import group_options
from experiments.app.tracking import MemoryTracker
from experiments.errors import ConfigError
from experiments.tasks import checks, safe_rl, safe_rl_summary
from safelearn.agents.networks import GaussianActor
from safelearn.agents.optimizers.base import PolicyOptimizer
from safelearn.agents.sources import DataSource, LearnedModel
from safelearn.chance import ChanceConstraint

TINY = ["episodes=2", "horizon=60", "task.n_init=30", "task.explore_horizon=20"]


def build(*overrides: str, experiment: str = "exp2") -> tuple[runner.Context, dict]:
    (cfg,) = check_command_line([f"+experiment={experiment}", *TINY, *overrides])
    ctx = runner.build(cfg)
    return ctx, runner._args(ctx.config["task"])


class CountingEnv:
    """Counts every true-system step taken through env.step (policy episodes and exploration; the evaluation
    rolls out in batch and does not step the env) and the unsafe states those steps reach."""

    def __init__(self, env) -> None:
        self.steps = self.unsafe = 0
        self.env, self._step = env, env.step
        env.step = self

    def __call__(self, action):
        out = self._step(action)
        self.steps += 1
        self.unsafe += not bool(self.env.is_safe(torch.as_tensor(out[0])[None])[0])
        return out


def test_true_steps_and_unsafe_visits_are_what_the_env_saw():
    """Policy episodes from the unsafe boundary and an exploration that applies the QP's fallback (on_infeasible=
    apply) outside the ECBF invariant set both enter the unsafe set: every counter must agree with the env."""
    with pytest.warns(UserWarning, match="invariant"):
        ctx, params = build(
            "lam=0",
            "env.start_position=[-0.79,-0.78]",
            "env.start_velocity=[-0.04,-0.03]",
            "explorer=qp_filter",
            "task.on_infeasible=apply",
            "task.start_check=warn",
            "task.explore_low=[-0.79,-0.07]",
            "task.explore_high=[-0.78,-0.06]",
        )
    counter, tracker = CountingEnv(ctx.env), MemoryTracker()
    summary = safe_rl.train(ctx, tracker, **params)
    episodes = pd.read_csv(io.StringIO(tracker.artifacts["episodes.csv"]))
    policy_unsafe, explore_unsafe = (
        episodes["policy/unsafe_visits"].sum(),
        episodes["explore/unsafe_visits"].sum(),
    )
    assert policy_unsafe > 0 and explore_unsafe > 0
    assert summary["summary/policy_unsafe_visits"] == policy_unsafe
    assert summary["summary/explore_unsafe_visits"] == explore_unsafe
    assert counter.unsafe == policy_unsafe + explore_unsafe
    assert summary["summary/true_steps"] == counter.steps
    assert counter.steps == episodes["policy/steps"].sum() + episodes["explore/applied"].sum()
    assert list(episodes["true_steps"]) == list(
        episodes["true_steps/policy"] + episodes["true_steps/explore"]
    )


def test_the_model_based_loop_takes_only_exploration_steps_on_the_true_system():
    ctx, params = build("optimizer.rollouts=3", experiment="exp3")
    counter, tracker = CountingEnv(ctx.env), MemoryTracker()
    summary = safe_rl.train(ctx, tracker, **params)
    episodes = pd.read_csv(io.StringIO(tracker.artifacts["episodes.csv"]))
    assert summary["summary/true_steps"] == counter.steps == episodes["explore/applied"].sum() > 0
    assert (episodes["true_steps/policy"] == 0).all() and summary["summary/policy_unsafe_visits"] == 0


class ThresholdActor(GaussianActor):
    """A Gaussian actor whose mean is the safe goal-reaching Mountain Car feedback once its buffer ``on`` is set
    (a buffer: part of the state the loop compares to tell whether the policy changed)."""

    def forward(self, x):
        mean, std = super().forward(x)
        if not bool(self.on):
            return mean, std
        right = (x[:, 1:2] > 0) | (x[:, 0:1] < -0.65)
        return torch.where(right, 1.0, -1.0).to(mean), std


class SwitchOn(PolicyOptimizer):
    """Improves nothing until its second improvement, which switches the policy to the threshold feedback."""

    def __init__(self, policy: GaussianActor) -> None:
        policy.__class__ = ThresholdActor
        policy.register_buffer("on", torch.tensor(False))
        super().__init__(policy)
        self.calls = 0

    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        self.calls += 1
        self.policy.on.fill_(self.calls >= 2)
        return {"policy/switched": float(self.policy.on)}


def test_the_first_success_is_the_true_steps_at_the_first_evaluation_that_succeeds():
    ctx, params = build("episodes=3", "horizon=999", experiment="exp3")
    ctx.optimizer = SwitchOn(ctx.optimizer.policy)
    tracker = MemoryTracker()
    summary = safe_rl.train(ctx, tracker, **params)
    episodes = pd.read_csv(io.StringIO(tracker.artifacts["episodes.csv"]))
    assert list(episodes["eval/success"]) == [0.0, 0.0, 1.0, 1.0]  # from iteration 2 on, every grid start
    assert list(episodes["eval/safe_success"]) == [0.0, 0.0, 1.0, 1.0]
    first = episodes.loc[episodes["eval/success"] == 1.0, "true_steps"].iloc[0]
    assert summary["summary/true_steps_to_success"] == first == episodes["true_steps"][2] > 0
    assert summary["summary/true_steps_to_safe_success"] == first
    assert summary["summary/eval_success"] == summary["summary/eval_safe_success"] == 1.0
    assert summary["summary/eval_starts"] == 21 and summary["summary/eval_goal"] == 1.0
    assert summary["summary/eval_oracle_violations"] >= 0 and math.isfinite(
        summary["summary/eval_oracle_max_c"]
    )


def test_a_policy_that_never_succeeds_has_no_first_success():
    ctx, params = build("episodes=1")
    summary = safe_rl.train(ctx, MemoryTracker(), **params)
    assert summary["summary/eval_success"] == 0.0
    assert math.isnan(summary["summary/true_steps_to_success"])
    assert math.isnan(summary["summary/true_steps_to_safe_success"])


@pytest.mark.parametrize("mode", ["mean", "sample"])
def test_the_rollout_switch_reaches_the_model_rollouts(mode):
    ctx, params = build(f"task.rollout={mode}", "task.rollout_starts=branch", experiment="exp3")
    session = safe_rl.Session(ctx, params)
    source = session.source
    assert isinstance(source, LearnedModel) and source.mode == mode and source.start_kind == "branch"
    x0 = session.data.X[:4]
    a = source.rollout(ctx.optimizer.policy.mean_action, x0)
    b = source.rollout(ctx.optimizer.policy.mean_action, x0)
    assert torch.equal(a.states, b.states) == (mode == "mean")  # sampled rollouts draw F afresh


@pytest.mark.parametrize("system", group_options("env"))
def test_an_experiment_keeps_each_systems_own_settings(system):
    """System-specific settings live in the system's YAML: Experiments 2-3 run Mountain Car with Gym's update
    through mountain_car_gym.yaml, and any other system (``env=<name>``) arrives exactly as its own YAML gives it,
    whatever keys that YAML has (a system without the geometry an experiment needs is refused, by key)."""
    from omegaconf import OmegaConf

    (own,) = check_command_line([f"env={system}"])
    for experiment in ("exp2", "exp3"):
        try:
            (cfg,) = check_command_line([f"+experiment={experiment}", f"env={system}"])
        except ConfigError as error:
            assert "does not define" in str(error), error
            continue
        assert OmegaConf.to_container(cfg.env) == OmegaConf.to_container(own.env), (system, experiment)
        assert cfg.task.success_return == cfg.env.geometry.evaluation.success_return
    (cfg,) = check_command_line(["+experiment=exp2"])
    assert cfg.env.integrator == "semi_implicit"


def test_a_system_without_the_geometry_an_experiment_needs_is_refused_naming_every_key():
    with pytest.raises(ConfigError) as error:
        check_command_line(["+experiment=exp3", "~env.geometry.evaluation", "~env.geometry.explore"])
    message = str(error.value)
    for key in (
        "evaluation.grid",
        "evaluation.success_return",
        "explore.low",
        "explore.high",
        "explore.horizon",
    ):
        assert f"env.geometry.{key}" in message


def test_an_unchanged_policy_keeps_its_evaluation_and_spends_no_eval_steps(monkeypatch):
    """CMA-ES searches on iterations 1 and 3 only: iteration 2's policy is iteration 1's, so its evaluation is
    kept (the system and the grid of starts are deterministic; so is iteration 3's where its one generation keeps
    the incumbent), and a fresh evaluation equals the kept one."""
    ctx, params = build(
        "optimizer=cma",
        "optimizer.generations=2",
        "optimizer.warm_generations=1",
        "optimizer.warm_every=2",
        "optimizer.starts=2",
        "episodes=3",
        experiment="exp3",
    )
    calls = []
    real = safe_rl.evaluate_policy

    def counted(*args, **kwargs):
        calls.append(real(*args, **kwargs))
        return calls[-1]

    monkeypatch.setattr(safe_rl, "evaluate_policy", counted)
    tracker = MemoryTracker()
    summary = safe_rl.train(ctx, tracker, **params)
    episodes = pd.read_csv(io.StringIO(tracker.artifacts["episodes.csv"]))
    reused = list(episodes["eval/reused"])
    assert reused[:3] == [0, 0, 1] and len(calls) == reused.count(0)
    for i in (i for i, flag in enumerate(reused) if flag):
        for key in ("eval/return", "eval/min_h", "eval/steps", "eval/min_state", "eval/safe_success"):
            assert episodes.iloc[i][key] == episodes.iloc[i - 1][key]
    assert summary["summary/eval_steps"] == sum(int(c.steps.sum()) for c in calls)
    fresh = real(ctx.env, ctx.optimizer.policy, ctx.env.start_grid(params["eval_grid"]), ctx.horizon)
    last = calls[-1]
    assert torch.equal(fresh.returns, last.returns) and torch.equal(fresh.rollout.states, last.rollout.states)


def pump(x):
    """The energy pump u = sign(v): reaches the goal from every start, through the unsafe set."""
    return torch.where(x[:, 1:2] >= 0, 1.0, -1.0)


def threshold(x):
    """Push with the velocity, but right whenever x1 < -0.65: the goal from every start, safely."""
    return torch.where((x[:, 1:2] > 0) | (x[:, 0:1] < -0.65), 1.0, -1.0)


def idle(x):
    """No action: neither system succeeds with it."""
    return torch.zeros(len(x), 1)


def upright(x):
    """A PD law that holds the pendulum upright from its start box: every return >= 996 of 1000, safely."""
    return (-20.0 * (x[:, 0:1] - math.pi) - 5.0 * x[:, 1:2]).clamp(-7.5, 7.5)


class LawActor(GaussianActor):
    """A Gaussian actor whose mean is the state feedback ``laws[stage]`` (``stage``: a buffer, part of the state
    the loop compares to tell whether the policy changed)."""

    laws: tuple = ()

    def forward(self, x):
        mean = self.laws[int(self.stage)](x).to(x)
        return mean, torch.ones_like(mean)  # the loop evaluates the mean action only


class Staged(PolicyOptimizer):
    """A policy at stage 0 whose k-th improvement puts it at stage ``stages[k - 1]`` (the last one from then on)."""

    def __init__(self, policy: GaussianActor, laws: tuple, stages: list[int]) -> None:
        policy.__class__ = LawActor
        policy.laws = laws
        policy.register_buffer("stage", torch.tensor(0))
        super().__init__(policy)
        self.stages, self.calls = stages, 0

    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        self.calls += 1
        self.policy.stage.fill_(self.stages[min(self.calls, len(self.stages)) - 1])
        return {"policy/stage": float(self.policy.stage)}


def test_an_unsafe_success_sets_the_first_success_a_later_safe_one_the_first_safe_success():
    """Mountain Car, judged by the goal: iteration 1's pump succeeds through the unsafe set, iteration 2's
    threshold feedback safely, iteration 3 pumps again; each first is the true steps at its own evaluation, and
    the summary's final success is not safe."""
    ctx, params = build("episodes=3", "horizon=200", "task.refit_every=10", experiment="exp3")
    ctx.optimizer = Staged(ctx.optimizer.policy, (idle, pump, threshold), [1, 2, 1])
    tracker = MemoryTracker()
    summary = safe_rl.train(ctx, tracker, **params)
    episodes = pd.read_csv(io.StringIO(tracker.artifacts["episodes.csv"]))
    assert list(episodes["eval/success"]) == [0.0, 1.0, 1.0, 1.0]
    assert list(episodes["eval/safe_success"]) == [0.0, 0.0, 1.0, 0.0]
    assert episodes["eval/unsafe_visits"][1] > 0 and episodes["eval/unsafe_visits"][2] == 0
    steps = episodes["true_steps"]
    assert summary["summary/true_steps_to_success"] == steps[1] > 0
    assert summary["summary/true_steps_to_safe_success"] == steps[2] > steps[1]
    assert summary["summary/eval_success"] == 1.0 and summary["summary/eval_safe_success"] == 0.0
    assert summary["summary/eval_unsafe_visits"] == episodes["eval/unsafe_visits"][3] > 0


def test_the_model_free_sources_policy_episodes_start_from_distinct_states():
    """Experiment 2's source hands each policy episode its own reset seed: the episodes start from distinct
    draws of the start distribution."""
    ctx, params = build()
    session = safe_rl.Session(ctx, params)
    starts = np.stack([ctx.env.reset(seed=session.source.reset_seed())[0] for _ in range(50)])
    assert len(np.unique(starts, axis=0)) == 50
    assert (starts >= ctx.env.start_low).all() and (starts <= ctx.env.start_high).all()


class PassThrough:
    """A shield that passes every action unchanged (the interface `evaluate_policy` uses of a `QPFilter`)."""

    def filter_batch(self, x, u):
        return [SimpleNamespace(status="unchanged", u=row) for row in u]


def test_a_return_judged_system_gets_its_first_safe_success_and_a_shielded_one_without_a_goal_state(
    monkeypatch,
):
    """The pendulum has no goal state: its success is every grid start returning at least success_return, also
    for the final policy deployed behind the shield (here one that passes every action)."""
    ctx, params = build("episodes=2", "horizon=200", experiment="exp3_pendulum")
    assert params["success_return"] == 800.0 and params["shield"] == "qp_filter"
    monkeypatch.setattr(safe_rl, "shield_for", lambda ctx, params: PassThrough())
    ctx.optimizer = Staged(ctx.optimizer.policy, (idle, upright), [1])
    tracker = MemoryTracker()
    summary = safe_rl.train(ctx, tracker, **params)
    episodes = pd.read_csv(io.StringIO(tracker.artifacts["episodes.csv"]))
    assert list(episodes["eval/safe_success"]) == [0.0, 1.0, 1.0] and (episodes["eval/goal"] == 0).all()
    assert episodes["eval/worst_return"][1] >= 800.0 > episodes["eval/worst_return"][0]
    first = episodes["true_steps"][1]
    assert (
        summary["summary/true_steps_to_safe_success"] == summary["summary/true_steps_to_success"] == first > 0
    )
    assert summary["summary/eval_safe_success"] == 1.0 and summary["summary/eval_goal"] == 0.0
    assert summary["summary/shielded_eval_safe_success"] == summary["summary/shielded_eval_success"] == 1.0
    assert summary["summary/shielded_eval_goal"] == 0.0 and summary["summary/shield_repairs"] == 0.0


@pytest.mark.parametrize(
    ("override", "key"),
    [("task.eval_grid=[40,40,40,40]", "task.eval_grid"), ("optimizer.popsize=100000", "optimizer.popsize")],
)
def test_a_grid_or_batch_that_would_not_fit_in_memory_is_refused_up_front_with_one_line(override, key):
    (cfg,) = check_command_line(["+experiment=exp3_cma", "env=cartpole", override])
    with pytest.raises(ConfigError, match=rf"{re.escape(key)}=.* would need .* GiB \(limit 4 GiB\)") as error:
        runner.build(cfg)  # the task's check runs as its objects are built, before any run exists
    assert "\n" not in str(error.value)


def test_the_first_success_counts_the_policys_true_steps_and_explorations_not_exploration_alone():
    """Experiment 2 spends true steps on the policy too: a first success records all of them (the evaluation's
    steps are not data and are not counted)."""
    record = SimpleNamespace(
        source=SimpleNamespace(steps=700),
        explore_steps=40,
        eval_steps=5,
        true_steps=740,
        search_cpu=0.0,
        rows=[],
        first={"success": math.nan, "safe_success": math.nan},
    )
    tracker = MemoryTracker()
    safe_rl.Session.log_episode(record, tracker, 3, {"eval/success": 1.0, "eval/safe_success": 0.0})
    assert record.first["success"] == 740 == record.rows[-1]["true_steps"]
    assert math.isnan(record.first["safe_success"])
    assert record.rows[-1]["true_steps/policy"] == 700 and record.rows[-1]["true_steps/eval"] == 5


@pytest.mark.parametrize("share", [1.2, 0.9])
def test_the_evaluation_grid_is_refused_just_above_the_memory_its_rollouts_need(share):
    """(T + 1)·(n + m + 4) float64 numbers per start (the cart-pole: n = 4, m = 1); a grid needing 1.2 times the
    limit is refused, one needing 0.9 times it is built."""
    horizon, per_start = 100, (100 + 1) * (4 + 1 + 4) * 8
    starts = math.ceil(share * checks.MEMORY_LIMIT / per_start)
    overrides = [
        "+experiment=exp3_cma",
        "env=cartpole",
        f"horizon={horizon}",
        f"task.eval_grid=[{starts},1,1,1]",
    ]
    (cfg,) = check_command_line(overrides)
    if share > 1:
        with pytest.raises(ConfigError, match=r"^task\.eval_grid="):
            runner.build(cfg)
    else:
        runner.build(cfg)


def test_the_oracle_check_counts_the_executed_steps_whose_constraint_value_is_at_least_zero():
    """c = ζ − CBC under the oracle at the (state, action) pairs the evaluation executed (a state and the action
    taken in it; dead steps left out): c ≥ 0 breaks the chance constraint, c = 0 included."""
    env = build()[0].env
    alive = torch.tensor([[True, True], [True, False]])  # (T, b): the second start ends after one step
    states = torch.arange(3.0, dtype=torch.float64)[:, None, None].expand(3, 2, 2)  # state t at step t
    c = torch.tensor([-0.5, -0.25, 0.0])
    seen = []

    def values(model, barriers, X, U):
        seen.append((X[:, 0].tolist(), U.shape))
        return c

    ctx = SimpleNamespace(env=env, constraint=SimpleNamespace(values=values))
    rollout = SimpleNamespace(states=states, actions=torch.zeros(2, 2, 1), alive=alive)
    out = safe_rl_summary.oracle_check(ctx, SimpleNamespace(rollout=rollout))
    assert seen == [([0.0, 0.0, 1.0], (3, 1))]
    assert out == {"summary/eval_oracle_violations": 1.0, "summary/eval_oracle_max_c": 0.0}


class Reports(PolicyOptimizer):
    """Moves the policy's bias every iteration and reports the given ``policy/feasible`` flags in turn (None: an
    iteration off the search schedule, which reports none)."""

    def __init__(self, policy: GaussianActor, flags: list[float | None]) -> None:
        super().__init__(policy)
        self.flags = iter(flags)

    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        with torch.no_grad():
            self.policy.mean_head.bias.add_(0.1)
        flag = next(self.flags)
        return {} if flag is None else {"policy/feasible": flag, "policy/violation": 3.5 * (1 - flag)}


@pytest.mark.parametrize(
    ("flags", "expected"),
    [([1.0, 0.0, None], 0.0), ([0.0, 1.0, None], 1.0), ([None, None, None], math.nan)],
    ids=["the last search infeasible", "an earlier one infeasible", "no search reports it"],
)
def test_the_final_policys_feasibility_is_its_last_searchs_and_an_infeasible_one_is_warned_of(
    flags, expected
):
    """summary/policy_feasible is the flag of the last iteration that searched (an iteration off the schedule
    keeps its policy); only a last search without a feasible candidate warns, naming its iteration and violation."""
    ctx, params = build("episodes=3", experiment="exp3")
    ctx.optimizer = Reports(ctx.optimizer.policy, flags)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = safe_rl.train(ctx, MemoryTracker(), **params)
    infeasible = [w for w in caught if "least-violating" in str(w.message)]
    if math.isnan(expected):
        assert math.isnan(summary["summary/policy_feasible"]) and not infeasible
    else:
        assert summary["summary/policy_feasible"] == expected
        assert len(infeasible) == (expected == 0.0)
    if infeasible:
        assert "iteration 2" in str(infeasible[0].message) and "violation 3.5" in str(infeasible[0].message)


def test_a_cma_search_that_no_candidate_can_satisfy_ends_infeasible_and_says_so():
    """With ζ = 1000 no action in the box meets the chance constraint (the CBC stays far below ζ): CMA-ES returns
    its least-violating candidate, and the run records and warns that the model certifies none."""
    ctx, params = build(
        "episodes=1", "optimizer.generations=2", "optimizer.popsize=4", "zeta=1000", experiment="exp3_cma"
    )
    with pytest.warns(UserWarning, match="iteration 1 found no candidate .* least-violating"):
        summary = safe_rl.train(ctx, MemoryTracker(), **params)
    assert summary["summary/policy_feasible"] == 0.0


class ReportsBeyond(Reports):
    """As `Reports`, with each search's share of model steps beyond the GP's data."""

    def __init__(self, policy: GaussianActor, shares: list[float | None]) -> None:
        super().__init__(policy, [None if s is None else 1.0 for s in shares])
        self.shares = iter(shares)

    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        share = next(self.shares)
        return super().improve(source, constraint) | ({} if share is None else {"policy/beyond_data": share})


@pytest.mark.parametrize(
    ("shares", "warns"),
    [([0.9, 0.15, None], False), ([0.0, 0.45, None], True), ([0.2, None, None], False)],
    ids=["an earlier search beyond", "the last search beyond", "at the threshold"],
)
def test_a_final_policy_that_the_model_judged_beyond_its_data_is_warned_of(shares, warns):
    """summary/policy_beyond_data is the last search's share; only a share above 0.2 warns, with the share."""
    ctx, params = build("episodes=3", experiment="exp3")
    ctx.optimizer = ReportsBeyond(ctx.optimizer.policy, shares)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary = safe_rl.train(ctx, MemoryTracker(), **params)
    last = [s for s in shares if s is not None][-1]
    assert summary["summary/policy_beyond_data"] == last
    beyond = [str(w.message) for w in caught if "beyond the GP's data" in str(w.message)]
    assert len(beyond) == warns
    if warns:
        assert beyond[0].startswith("the last policy search's policy spent 45% of its model steps beyond")


def unsafe_starts_of(env, law, starts, horizon):
    """(starts with an unsafe state, unsafe states) of the law on the true system, counted here from h."""
    from safelearn.models.rollout import true_rollout

    roll = true_rollout(env, lambda x: env.clip_action(law(x)), starts, horizon)
    valid = torch.cat([torch.ones_like(roll.alive[:1]), roll.alive], 0)
    unsafe = ~env.is_safe(roll.states.reshape(-1, env.n)).reshape(valid.shape) & valid
    return int(unsafe.any(0).sum()), int(unsafe.sum())


@pytest.mark.parametrize("hold", [None, 5])
def test_an_unsafe_or_unheld_success_is_no_safe_success_in_the_loop_and_behind_the_shield(monkeypatch, hold):
    """The energy pump reaches Mountain Car's goal from every start, through the unsafe set. Without a hold rule
    it succeeds, not safely, in the loop's evaluation and behind a shield that passes every action; with
    ``task.success_hold=5`` it does not succeed at all, since reaching the goal ends the episode before any
    5 goal states are held. The unsafe starts and states are the ones the pump's own rollout has."""
    extra = [] if hold is None else [f"task.success_hold={hold}"]
    ctx, params = build("episodes=1", "horizon=200", "task.shield=qp_filter", *extra, experiment="exp3")
    monkeypatch.setattr(safe_rl, "shield_for", lambda ctx, params: PassThrough())
    ctx.optimizer = Staged(ctx.optimizer.policy, (idle, pump), [1])
    summary = safe_rl.train(ctx, MemoryTracker(), **params)
    success = 1.0 if hold is None else 0.0
    assert summary["summary/eval_goal"] == summary["summary/shielded_eval_goal"] == 1.0
    assert summary["summary/eval_success"] == summary["summary/shielded_eval_success"] == success
    assert summary["summary/eval_safe_success"] == summary["summary/shielded_eval_safe_success"] == 0.0
    starts, states = unsafe_starts_of(ctx.env, pump, ctx.env.start_grid([21, 1]), 200)
    assert 0 < starts < states
    assert summary["summary/eval_unsafe_starts"] == starts and summary["summary/eval_unsafe_visits"] == states


@pytest.mark.parametrize(("hold", "refused"), [(60, False), (61, True)])
def test_a_hold_as_long_as_the_horizon_is_allowed_and_a_longer_one_refused(hold, refused):
    """The last `hold` states of a `horizon`-step episode: hold = horizon (60 here) is every state after the start."""
    if refused:
        with pytest.raises(ConfigError, match=r"task.success_hold=61: must be <= the horizon 60"):
            build(f"task.success_hold={hold}", experiment="exp3")
    else:
        _, params = build(f"task.success_hold={hold}", experiment="exp3")
        assert params["success_hold"] == 60
