"""Evaluation of a policy on the true system, plain and behind the CBF-QP filter (safelearn.agents.episodes), and
its success and safe success: by the goal (Mountain Car) or, with a target, by the return (the pendulum)."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from safelearn.agents.actor_critic import ActorCritic
from safelearn.agents.affine import AffineActor
from safelearn.agents.episodes import Evaluation, evaluate_policy, policy_episode
from safelearn.agents.features import RBFFeatures
from safelearn.agents.networks import GaussianActor, LinearCritic
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.envs.cartpole import CartPoleEnv
from safelearn.exploration.qp_filter import QPFilter
from safelearn.models import OracleModel
from safelearn.models.rollout import true_rollout
from tests.agents.known_cases import AT_THE_LIMIT, Blind, pump, threshold

CONSTRAINT = ChanceConstraint(0.95, 0.1)

STARTS = torch.tensor([[math.pi, 0.0], [math.pi - 0.3, 0.0], [math.pi + 0.3, -0.3]], dtype=torch.float64)


def pushing_actor(torque: float) -> GaussianActor:
    """A policy whose mean action is the constant ``torque`` (negative: toward the unsafe sector)."""
    states = np.random.default_rng(0).uniform([0.0, -8.0], [6.3, 8.0], size=(200, 2))
    actor = GaussianActor(RBFFeatures(n_components=40, seed=0).fit(states), 1, seed=0)
    with torch.no_grad():
        actor.mean_head.weight.zero_()
        actor.mean_head.bias.fill_(torque)
    return actor


def shield(env: PendulumEnv, k_alpha: tuple[float, float] | None) -> QPFilter:
    barrier = env.barriers[0] if k_alpha is None else env.barriers[0].with_gains(k_alpha)
    return QPFilter(OracleModel(env), barrier, env.action_low, env.action_high, CONSTRAINT)


def test_the_shield_keeps_a_policy_that_drives_into_the_sector_safe_with_gains_the_torque_can_follow():
    env = PendulumEnv()
    actor = pushing_actor(-7.5)
    plain = evaluate_policy(env, actor, STARTS, 200)
    assert (plain.unsafe_visits > 0).all() and not plain.shielded
    assert "eval/shield_repairs" not in plain.metrics()
    slow = evaluate_policy(env, actor, STARTS, 200, shield(env, (0.04, 0.4)))  # poles at -0.2 s⁻¹
    assert (slow.unsafe_visits == 0).all() and (slow.min_h > 0).all()
    assert slow.shield_repairs > 0 and slow.metrics()["eval/shield_repairs"] == slow.shield_repairs
    # the pendulum's own gains (poles at -2 s⁻¹) brake too late for |u| <= 7.5 against gravity: even with the
    # exact model the filter falls back and the pendulum enters the sector
    fast = evaluate_policy(env, actor, STARTS, 200, shield(env, None))
    assert (fast.unsafe_visits > 0).all() and fast.shield_fallbacks > 0


def test_an_unshielded_evaluation_applies_the_clipped_mean_action():
    env = PendulumEnv()
    actor = pushing_actor(-20.0)  # beyond the box: the system sees -7.5
    roll = evaluate_policy(env, actor, STARTS[:1], 5).rollout
    assert torch.all(roll.actions[roll.alive] == -7.5)


class Feedback(torch.nn.Module):
    """A Mountain Car state feedback as a policy whose sample differs from its mean action."""

    def __init__(self, law) -> None:
        super().__init__()
        self.law = law

    def mean_action(self, x: torch.Tensor) -> torch.Tensor:
        return self.law(x)

    def sample(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        return self.law(x) + 5.0 * torch.randn(x.shape[0], 1, generator=generator, dtype=torch.float64)


def test_an_evaluation_that_reaches_the_goal_from_every_start_succeeds_and_safely():
    env = MountainCarEnv(integrator="semi_implicit")
    starts = env.start_grid([21, 1])
    result = evaluate_policy(env, Feedback(threshold), starts, 999)
    roll = result.rollout
    # recount from the trajectories: the goal flag is set at the state that reaches x1 >= 0.45
    goal_states = env.goal(roll.states[1:].reshape(-1, 2)).reshape(roll.alive.shape) & roll.alive
    assert bool(goal_states.any(0).all()) and bool(result.goal.all())
    assert torch.equal(result.steps, roll.alive.sum(0)) and bool((roll.terminated.sum(0) == 1).all())
    last = roll.states[result.steps, torch.arange(21)]  # the state each episode ended in
    assert bool((last[:, 0] >= 0.45).all())
    assert int(result.unsafe_visits.sum()) == 0 and result.success() and result.safe_success()
    metrics = result.metrics()
    assert metrics["eval/success"] == metrics["eval/safe_success"] == metrics["eval/goal"] == 1.0
    # the return: +100 at the goal, -0.1 u^2 on every other step
    torch.testing.assert_close(result.returns, 100.0 - 0.1 * (result.steps - 1).double())


def test_an_evaluation_that_enters_the_unsafe_set_succeeds_but_not_safely():
    env = MountainCarEnv(integrator="semi_implicit")
    result = evaluate_policy(env, Feedback(pump), env.start_grid([5, 1]), 999)
    roll = result.rollout
    h = env.barriers[0].h(roll.states[1:].reshape(-1, 2)).reshape(roll.alive.shape)
    assert (
        torch.equal(result.unsafe_visits, ((h < 0) & roll.alive).sum(0))
        and int(result.unsafe_visits.sum()) > 0
    )
    assert result.success() and not result.safe_success()
    assert result.metrics()["eval/unsafe_starts"] == float((result.unsafe_visits > 0).sum())


def test_an_evaluation_takes_the_mean_action_not_a_sample():
    env = MountainCarEnv(integrator="semi_implicit")
    starts = env.start_grid([3, 1])
    result = evaluate_policy(env, Feedback(threshold), starts, 300)
    torch.testing.assert_close(result.rollout.states, true_rollout(env, threshold, starts, 300).states)


def test_success_by_a_return_needs_every_start():
    env = PendulumEnv()
    result = evaluate_policy(env, pushing_actor(0.0), STARTS, 50)
    lowest = float(result.returns.min())
    assert result.success(target=lowest) and not result.success(target=lowest + 1e-9)
    assert not result.success()  # no goal state: without a target nothing succeeds


def test_a_shielded_policy_episode_builds_one_form_a_step_when_the_filter_shares_model_and_barrier():
    """The filter reuses the episode's CBC form at x (same model and barrier): one form per step, and the
    episode is the one of a filter that computes its own."""
    calls = []

    class Counting(ChanceConstraint):
        def form(self, model, barrier, x):
            calls.append(len(x))
            return super().form(model, barrier, x)

    env, constraint = PendulumEnv(), Counting(0.95, 0.1)
    model = OracleModel(env)
    runs = []
    for barrier in (env.barriers, env.barriers.with_gains(env.barriers[0].k_alpha)):  # shared; an equal copy
        calls.clear()
        actor = pushing_actor(-2.0)
        agent = ActorCritic(actor, LinearCritic(actor.features, seed=1))
        filt = QPFilter(model, barrier, env.action_low, env.action_high, constraint)
        run = policy_episode(
            env, agent, model, constraint, lam=0.1, horizon=30, generator=torch.Generator().manual_seed(0),
            seed=0, shield=filt,
        )  # fmt: skip
        runs.append((run, len(calls)))
    (shared, n_shared), (own, n_own) = runs
    assert shared.steps == 30 and n_shared == 30 and n_own == 60
    assert torch.equal(torch.stack(shared.actions), torch.stack(own.actions))
    assert shared.shield_repairs == own.shield_repairs > 0


class Exact(Feedback):
    """The same state feedback as a policy that samples its mean action."""

    def sample(self, x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        return self.law(x)


def test_success_by_the_goal_needs_every_start():
    """Cut at the median episode length, the safe threshold feedback reaches the goal from some starts only."""
    env = MountainCarEnv(integrator="semi_implicit")
    starts = env.start_grid([21, 1])
    steps = evaluate_policy(env, Feedback(threshold), starts, 999).steps
    short = evaluate_policy(env, Feedback(threshold), starts, int(steps.median()))
    assert 0 < int(short.goal.sum()) < 21 and torch.equal(short.goal, steps <= int(steps.median()))
    assert not short.success() and not short.safe_success()
    assert 0.0 < short.metrics()["eval/goal"] < 1.0 and short.metrics()["eval/success"] == 0.0


def test_a_policy_episode_flags_the_goal_only_where_it_ends_at_the_goal():
    """An episode ended by the goal flags it; one ended by an unsafe state (terminate_unsafe) does not."""
    env = MountainCarEnv(integrator="semi_implicit", terminate_unsafe=True)
    model = OracleModel(env)

    def episode(law):
        agent = SimpleNamespace(actor=Exact(law))
        generator = torch.Generator().manual_seed(0)
        return policy_episode(
            env, agent, model, CONSTRAINT, lam=0.0, horizon=999, generator=generator, x0=np.array([-0.5, 0.0]),
            learn=False,
        )  # fmt: skip

    safe, pumped = episode(threshold), episode(pump)
    assert safe.goal and safe.states[-1][0] >= 0.45 and safe.unsafe_visits == 0
    assert pumped.unsafe_visits == 1 and not pumped.goal and pumped.states[-1][0] < -0.8


def test_a_shielded_policy_episode_counts_as_repairs_the_solved_qps_only():
    """Recount from the filter's own results: a repair is a step whose QP was solved, not every filtered step."""
    statuses = []

    class Recording(QPFilter):
        def filter(self, x, u, form=None):
            result = super().filter(x, u, form)
            statuses.append(result.status)
            return result

    env = PendulumEnv()
    model = OracleModel(env)
    filt = Recording(model, env.barriers[0], env.action_low, env.action_high, CONSTRAINT)
    run = policy_episode(
        env, SimpleNamespace(actor=Exact(lambda x: torch.full((len(x), 1), -2.0, dtype=torch.float64))), model,
        CONSTRAINT, lam=0.0, horizon=60, generator=torch.Generator().manual_seed(0), x0=np.array([math.pi, 0.0]),
        learn=False, shield=filt,
    )  # fmt: skip
    assert {"unchanged", "solved"} <= set(statuses) and len(statuses) == run.steps
    assert run.shield_repairs == statuses.count("solved")
    assert run.shield_fallbacks == statuses.count("fallback") + statuses.count("failed")


# ------------------------------------------------------------------------- success and safe success, judged
def upright(x: torch.Tensor) -> torch.Tensor:
    """A PD law that holds the pendulum upright from its whole start box: return >= 996 of 1000, never unsafe."""
    return (-20.0 * (x[:, 0:1] - math.pi) - 5.0 * x[:, 1:2]).clamp(-7.5, 7.5)


def test_a_pendulum_policy_that_holds_every_return_above_the_target_succeeds_safely_without_a_goal():
    env = PendulumEnv()
    result = evaluate_policy(env, Feedback(upright), env.start_grid([15, 7]), 200)
    assert float(result.returns.min()) >= 800.0 and int(result.unsafe_visits.sum()) == 0
    assert not bool(result.goal.any())  # the pendulum has no goal state: only the return can judge it
    assert result.success(target=800.0) and result.safe_success(target=800.0)
    metrics = result.metrics(target=800.0)
    assert metrics["eval/success"] == metrics["eval/safe_success"] == 1.0 and metrics["eval/goal"] == 0.0
    assert not result.safe_success() and result.metrics()["eval/safe_success"] == 0.0  # judged by the goal


def _judged(returns: list[float], goal: list[bool], unsafe: list[int]) -> Evaluation:
    """A three-start evaluation with these per-start returns, goal flags and unsafe-state counts."""
    base = evaluate_policy(PendulumEnv(), pushing_actor(0.0), STARTS, 2)
    return dataclasses.replace(
        base,
        returns=torch.tensor(returns, dtype=torch.float64),
        goal=torch.tensor(goal),
        unsafe_visits=torch.tensor(unsafe),
    )


JUDGED = {  # target, per start (returns, goal, unsafe states) -> (success, safe success)
    "goal everywhere, safe": (None, [1.0, 2.0, 3.0], [True] * 3, [0, 0, 0], True, True),
    "goal everywhere, one start unsafe": (None, [1.0, 2.0, 3.0], [True] * 3, [0, 2, 0], True, False),
    "goal from two starts of three": (None, [90.0] * 3, [True, False, True], [0, 0, 0], False, False),
    "no goal, whatever the returns": (None, [1e3] * 3, [False] * 3, [0, 0, 0], False, False),
    "every return >= target, no goal": (800.0, [800.0, 950.0, 1000.0], [False] * 3, [0, 0, 0], True, True),
    "every return >= target, one start unsafe": (800.0, [900.0] * 3, [False] * 3, [0, 0, 1], True, False),
    "one return below the target, goal everywhere": (
        800.0,
        [900.0, 799.9, 900.0],
        [True] * 3,
        [0] * 3,
        False,
        False,
    ),
    "a negative target": (-5.0, [-5.0, -4.0, 0.0], [False] * 3, [0, 0, 0], True, True),
}


@pytest.mark.parametrize("case", list(JUDGED))
def test_success_and_safe_success_judge_by_the_goal_without_a_target_and_by_the_return_with_one(case):
    target, returns, goal, unsafe, success, safe = JUDGED[case]
    result = _judged(returns, goal, unsafe)
    assert result.success(target) == success and result.safe_success(target) == safe
    metrics = result.metrics(target=target)
    assert (metrics["eval/success"], metrics["eval/safe_success"]) == (float(success), float(safe))
    assert metrics["eval/unsafe_starts"] == float(sum(u > 0 for u in unsafe))


def _lqr_actor() -> AffineActor:
    """The affine policy with the LQR of the true cart-pole (it holds the goal from every grid start)."""
    actor = AffineActor([2.0, 0.0, 0.0, 0.0], [-1.0], [1.0], lqr_q=[1.0, 1.0, 50.0, 1.0])
    actor.initialise(OracleModel(CartPoleEnv()))
    return actor


def test_a_goal_held_over_the_last_steps_is_a_success_and_reaching_it_once_is_not():
    env, actor = CartPoleEnv(), _lqr_actor()
    starts = env.start_grid([3, 3, 3, 3])
    held = evaluate_policy(env, actor, starts, 250, hold=50)
    states = held.rollout.states  # (251, 81, 4): by hand, the last 50 states all in the goal region
    by_hand = env.goal(states[-50:].reshape(-1, 4)).reshape(50, -1).all(0)
    assert torch.equal(held.held, by_hand) and held.success() and held.safe_success()
    assert not evaluate_policy(env, actor, starts, 250, hold=150).success()  # it arrives after step 100
    assert evaluate_policy(env, actor, starts, 250).success()  # without hold: reaching the goal once suffices
    with pytest.raises(ValueError, match="hold=0"):
        evaluate_policy(env, actor, starts, 20, hold=0)


def test_the_evaluation_reports_each_barriers_closest_approach_unsafe_steps_and_which_binds():
    env, actor = CartPoleEnv(), _lqr_actor()
    starts = env.start_grid([3, 3, 3, 3])
    result = evaluate_policy(env, actor, starts, 120)
    metrics = result.metrics()
    states = result.rollout.states.reshape(-1, 4)
    for j, name in enumerate(env.barriers.names):
        assert metrics[f"eval/min_h/{name}"] == pytest.approx(float(env.barriers[j].h(states).min()))
        assert metrics[f"eval/unsafe_visits/{name}"] == 0.0
    assert sum(metrics[f"eval/binding/{name}"] for name in env.barriers.names) == 81
    assert (
        metrics["eval/binding/pole_right"] > 0
    )  # the pole swings towards its right limit as the cart starts
    assert metrics["eval/min_h"] == min(metrics[f"eval/min_h/{n}"] for n in env.barriers.names)
    assert (
        "eval/min_h/sector"
        not in evaluate_policy(
            PendulumEnv(), pushing_actor(0.0), torch.tensor([[3.0, 0.0]], dtype=torch.float64), 5
        ).metrics()
    )  # one barrier: no per-barrier columns


def test_worst_return_is_the_lowest_and_return_the_mean_over_the_starts():
    metrics = _judged([3.0, -6.0, 12.0], [True] * 3, [0] * 3).metrics()
    assert metrics["eval/worst_return"] == -6.0 and metrics["eval/return"] == 3.0


def test_the_goal_held_means_the_last_hold_states_exactly_and_hold_may_be_the_whole_horizon():
    """From the step where each trajectory enters the goal region for good, by hand: the shortest such stay, s,
    is held by every start, s + 1 is not; hold = T is allowed (the start is not in the goal: not held)."""
    env, actor = CartPoleEnv(), _lqr_actor()
    starts = env.start_grid([3, 3, 3, 3])[[0, 40, 80]]
    plain = evaluate_policy(env, actor, starts, 200)
    inside = env.goal(plain.rollout.states.reshape(-1, 4)).reshape(201, 3)  # (T+1, b) x_t in the goal region
    # the goal states each trajectory ends with: the length of its final stay in the goal region
    stays = [int(torch.cumprod(inside.flip(0)[:, i].int(), 0).sum()) for i in range(3)]
    s = min(stays)
    assert 0 < s < 100 and bool(plain.rollout.alive.all())
    for hold, held in ((s, [True] * 3), (s + 1, [stay > s for stay in stays])):
        result = evaluate_policy(env, actor, starts, 200, hold=hold)
        assert result.held.tolist() == held and result.success() == all(held), hold
    assert not bool(evaluate_policy(env, actor, starts, 200, hold=200).held.any())
    with pytest.raises(ValueError, match="hold=201"):
        evaluate_policy(env, actor, starts, 200, hold=201)


def test_a_goal_is_held_only_by_a_trajectory_that_runs_the_whole_horizon():
    """Mountain Car ends an episode at the goal: with hold = 1 only the start whose episode ends on the last step
    of the horizon holds it; the others reached it earlier and stopped (their last state repeats the goal)."""
    env = MountainCarEnv(integrator="semi_implicit")
    starts = env.start_grid([3, 1])
    steps = evaluate_policy(env, Feedback(threshold), starts, 999).steps
    horizon = int(steps.max())
    result = evaluate_policy(env, Feedback(threshold), starts, horizon, hold=1)
    assert bool(result.goal.all()) and 0 < int((steps == horizon).sum()) < 3
    assert torch.equal(result.held, steps == horizon) and not result.success()


def test_the_closest_approach_counts_the_start_state():
    """min_h is the least h over x_0..x_T: the upright feedback moves away from the sector from some starts, whose
    closest approach is their start."""
    env = PendulumEnv()
    starts = env.start_grid([3, 3])
    result = evaluate_policy(env, Feedback(upright), starts, 20)
    h = env.barriers[0].h(result.rollout.states.reshape(-1, 2)).reshape(21, -1)
    torch.testing.assert_close(result.min_h, h.min(0).values, rtol=0, atol=0)
    assert bool((h[0] < h[1:].min(0).values).any())  # some start is strictly the closest approach


# carts at rest upright: on the right end of the track (h_track_right = 0), beyond it
def test_a_state_on_the_barrier_h_equal_zero_is_safe():
    """A cart at rest with no force stays where it is: at x = 2.4 the right track barrier is 0 exactly (safe), at
    2.5 it is −0.1 (unsafe) in each of the 5 steps."""
    env = CartPoleEnv(terminate_unsafe=False)
    result = evaluate_policy(
        env, Feedback(lambda x: torch.zeros(len(x), 1, dtype=torch.float64)), AT_THE_LIMIT, 5
    )
    assert result.min_h.tolist() == [0.0, pytest.approx(-0.1)]
    assert result.unsafe_visits.tolist() == [0, 5] and result.unsafe_each[:, 1].tolist() == [0, 5]
    assert result.metrics()["eval/unsafe_visits/track_right"] == 5.0


def test_a_failed_filter_call_counts_as_a_fallback_in_evaluations_and_policy_episodes():
    env = PendulumEnv()
    blind = QPFilter(Blind(env), env.barriers[0], env.action_low, env.action_high, CONSTRAINT)
    evaluation = evaluate_policy(env, pushing_actor(2.0), STARTS, 4, blind)
    assert (evaluation.shield_fallbacks, evaluation.shield_repairs) == (12, 0)  # 3 starts, 4 steps
    agent = SimpleNamespace(actor=Exact(lambda x: torch.full((len(x), 1), 2.0, dtype=torch.float64)))
    run = policy_episode(
        env, agent, OracleModel(env), CONSTRAINT, lam=0.0, horizon=4, generator=torch.Generator().manual_seed(0),
        x0=np.array([math.pi, 0.0]), learn=False, shield=blind,
    )  # fmt: skip
    assert (run.shield_fallbacks, run.shield_repairs) == (4, 0)
    assert torch.equal(torch.stack(run.actions), torch.zeros(4, 1, dtype=torch.float64))  # clip(0, low, high)


def test_the_filter_repairs_the_box_clipped_action_so_clipping_is_no_repair():
    """u = +20 beyond the box: the filter sees +7.5, which it admits unchanged near the top; +20 itself would have
    been 'solved'. The evaluation and the policy episode both count no repair."""
    env = PendulumEnv()
    filt = shield(env, None)
    x = torch.tensor([math.pi, 0.0], dtype=torch.float64)
    assert filt.filter(x, torch.tensor([20.0], dtype=torch.float64)).status == "solved"
    evaluation = evaluate_policy(env, pushing_actor(20.0), STARTS, 3, filt)
    assert evaluation.shield_repairs == 0 and bool((evaluation.rollout.actions == 7.5).all())
    agent = SimpleNamespace(actor=Exact(lambda x: torch.full((len(x), 1), 20.0, dtype=torch.float64)))
    run = policy_episode(
        env, agent, OracleModel(env), CONSTRAINT, lam=0.0, horizon=3, generator=torch.Generator().manual_seed(0),
        x0=x.numpy(), learn=False, shield=filt,
    )  # fmt: skip
    assert run.shield_repairs == 0
    assert torch.equal(torch.stack(run.actions), torch.full((3, 1), 7.5, dtype=torch.float64))


class Fixed(ChanceConstraint):
    """c⁽ʳ⁾ (3.7) fixed at ``value`` for every action."""

    def __init__(self, value: float) -> None:
        super().__init__(0.95, 0.1)
        self.value = value

    def function(self, form):
        return lambda u: torch.full((len(u),), self.value, dtype=torch.float64)


@pytest.mark.parametrize(("c", "rate"), [(-1e-9, 0.0), (0.0, 1.0), (math.inf, 1.0)])
def test_a_policy_episode_counts_a_violation_wherever_c_is_not_below_zero(c, rate):
    env = PendulumEnv()
    run = policy_episode(
        env, SimpleNamespace(actor=Exact(upright)), OracleModel(env), Fixed(c), lam=0.0, horizon=5,
        generator=torch.Generator().manual_seed(0), x0=np.array([math.pi, 0.0]), learn=False,
    )  # fmt: skip
    assert run.metrics()["policy/violation_rate"] == rate


def test_a_policy_episodes_min_h_is_its_closest_approach_not_its_last_state():
    env = MountainCarEnv(integrator="semi_implicit")
    run = policy_episode(
        env, SimpleNamespace(actor=Exact(threshold)), OracleModel(env), CONSTRAINT, lam=0.0, horizon=999,
        generator=torch.Generator().manual_seed(0), x0=np.array([-0.5, 0.0]), learn=False,
    )  # fmt: skip
    h = env.barriers[0].h(torch.stack(run.states))
    assert run.min_h == float(h.min()) and run.min_h < float(h[-1])
