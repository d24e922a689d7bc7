"""The actor-critic's updates on the true system and on the model (Algorithm 3, lines 2–5): the terminal flag of
the TD target, λ in the surrogate, and what the update is given, recorded at the update itself."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch

from safelearn import safety
from safelearn.agents.actor_critic import ActorCritic
from safelearn.agents.episodes import policy_episode
from safelearn.agents.model_based import model_policy_update
from safelearn.agents.networks import LinearCritic
from safelearn.agents.policy import rbf_policy
from safelearn.agents.sources import LearnedModel
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv
from safelearn.models.oracle import OracleModel
from safelearn.seeding import Streams

DT = torch.float64
ENV = MountainCarEnv(integrator="semi_implicit")
CONSTRAINT = ChanceConstraint(0.95, 0.1)


def agent(seed: int = 0, push: float | None = None) -> ActorCritic:
    actor = rbf_policy(ENV, Streams(seed), low=[-1.2, -0.07], high=[0.6, 0.07], n_features=40)
    if push is not None:  # a policy that pushes with mean `push` and small noise
        with torch.no_grad():
            actor.mean_head.weight.zero_()
            actor.mean_head.bias.fill_(push)
            actor.std_head.weight.zero_()
            actor.std_head.bias.fill_(-5.0)
    return ActorCritic(actor, LinearCritic(actor.features, seed=1), actor_lr=1e-2, critic_lr=1e-2)


def recorded(learner: ActorCritic) -> list[dict]:
    """Record every update's batch and the critic's v(x), v(x') before it (`update` and the model-based
    inner loop both go through `update_on_features`)."""
    calls, update = [], learner.update_on_features

    def spy(phi, phi_next, x, u, reward, terminal, c, lam, constraint=None):
        with torch.no_grad():
            values = (learner.critic.value(phi).clone(), learner.critic.value(phi_next).clone())
        info = update(phi, phi_next, x, u, reward, terminal, c, lam, constraint=constraint)
        calls.append(
            {"terminal": terminal, "c": c, "lam": lam, "v": values, "reward": reward, "info": info}
            | {"x": x, "u": u, "phi_next": phi_next, "constraint": constraint}
        )
        return info

    learner.update_on_features = spy
    return calls


def test_a_policy_episode_that_reaches_the_goal_ends_with_a_terminal_update_without_bootstrap():
    learner = agent(push=1.0)
    calls = recorded(learner)
    run = policy_episode(
        ENV,
        learner,
        OracleModel(ENV),
        CONSTRAINT,
        lam=0.0,
        horizon=50,
        generator=torch.Generator(),
        x0=np.array([0.30, 0.03]),
    )
    assert run.goal and run.steps == len(calls) < 50
    assert [bool(c["terminal"][0]) for c in calls] == [False] * (len(calls) - 1) + [True]
    last = calls[-1]
    v_x, _ = last["v"]
    torch.testing.assert_close(last["info"].td_error, last["reward"] - v_x)  # no γ·v(x') at the goal
    first = calls[0]
    v_x, v_next = first["v"]
    torch.testing.assert_close(first["info"].td_error, first["reward"] + 0.99 * v_next - v_x)


def test_lam_enters_the_model_based_update():
    starts = torch.tensor([[-0.75, -0.03], [-0.5, 0.0]], dtype=DT)
    weights = []
    for lam in (0.0, 2.0):
        learner = agent(seed=3)
        calls = recorded(learner)
        source = LearnedModel(ENV, OracleModel(ENV), 30, np.random.default_rng(0))
        update = model_policy_update(
            learner, source, CONSTRAINT, starts, lam=lam, generator=torch.Generator().manual_seed(0)
        )
        assert all(call["lam"] == lam for call in calls) and len(calls) == 30
        for call in calls:  # the penalty the critic sees is λ·c of (3.13), literal
            torch.testing.assert_close(call["info"].penalty, lam * call["c"])
        assert (update.penalty != 0) == (lam > 0)
        weights.append(learner.actor.mean_head.weight.detach().clone())
    assert not torch.equal(weights[0], weights[1])


def test_model_rollouts_pass_their_terminal_steps_to_the_update():
    learner = agent(push=1.0)
    calls = recorded(learner)
    starts = torch.tensor([[0.30, 0.03], [-0.5, 0.0]], dtype=DT)  # the first reaches the goal soon
    source = LearnedModel(ENV, OracleModel(ENV), 10, np.random.default_rng(0))
    model_policy_update(learner, source, CONSTRAINT, starts, lam=0.0, generator=torch.Generator())
    flags = [call["terminal"].tolist() for call in calls]
    assert flags[0] == [False, False] and [True] in [f[:1] for f in flags if len(f) == 2]
    done = next(i for i, f in enumerate(flags) if f[0])
    assert all(len(f) == 1 and f == [False] for f in flags[done + 1 :])  # the finished rollout drops out


def test_the_policy_search_and_the_actor_critic_share_the_policy_builder():
    build = functools.partial(rbf_policy, low=[-1.2, -0.07], high=[0.6, 0.07])
    a, b = build(env=ENV, streams=Streams(5)), build(env=ENV, streams=Streams(5))
    x = torch.tensor([[-0.5, 0.01]], dtype=DT)
    assert torch.equal(a.mean_action(x), b.mean_action(x)) and a.features.n_components == 400


def test_the_reparameterised_model_based_update_gets_the_chance_constraint_of_its_step():
    """With reparameterize, every batched step is given u -> c at that step's states (the pathwise penalty)."""
    learner = agent(seed=2)
    learner.reparameterize = True
    calls = recorded(learner)
    starts = torch.tensor([[-0.75, -0.03], [-0.5, 0.0]], dtype=DT)
    source = LearnedModel(ENV, OracleModel(ENV), 8, np.random.default_rng(0))
    update = model_policy_update(learner, source, CONSTRAINT, starts, lam=1.0, generator=torch.Generator())
    assert len(calls) == 8 and math.isfinite(update.penalty)
    for call in calls:  # the callable at the step's states gives the c the update was given for its actions
        u = call["u"]
        torch.testing.assert_close(call["constraint"](u), call["c"])


def test_the_model_update_reports_what_a_replay_of_its_rollouts_on_the_system_gives():
    """Under the oracle a model rollout is the true system's: replaying each rollout's actions with
    env.transition from its start gives the states, rewards, terminal flags and c (3.7, one state at a time)
    every batched step must be given, and the per-rollout return, steps, goal, unsafe visits, violation rate
    and penalty the update reports. Three rollouts: one reaches the goal early (the others run on without
    it), one enters the unsafe set x_1 < -0.8 and ends there, one runs the whole horizon; two epochs over
    the same data."""
    horizon, lam, epochs = 20, 0.5, 2
    learner = agent(push=1.5)  # raw samples ≈ 1.5, outside the box [-1, 1]: the applied action is 1
    calls = recorded(learner)
    starts = torch.tensor([[0.30, 0.03], [-0.79, -0.06], [-0.5, 0.0]], dtype=DT)
    source = LearnedModel(ENV, OracleModel(ENV), horizon, np.random.default_rng(0))
    noise = torch.Generator().manual_seed(0)
    update = model_policy_update(learner, source, CONSTRAINT, starts, lam=lam, generator=noise, epochs=epochs)
    assert len(calls) == epochs * horizon
    first, second = calls[:horizon], calls[horizon:]
    for a, b in zip(first, second, strict=True):  # every epoch passes over the same transitions
        assert torch.equal(a["x"], b["x"]) and torch.equal(a["u"], b["u"]) and torch.equal(a["c"], b["c"])
    x, running = starts.clone(), [0, 1, 2]
    ret, steps, goal, unsafe, c_all, penalty = [0.0] * 3, [0] * 3, [False] * 3, 0, [], [0.0] * 3
    for call in first:  # the rows of step t are the rollouts still running, in order
        rows = torch.tensor(running)
        assert torch.allclose(call["x"], x[rows], rtol=0, atol=1e-12)
        assert (call["u"] - 1.5).abs().max() < 0.05  # the policy's raw sample, not the clipped action
        step = ENV.transition(x[rows], call["u"])
        form = safety.cbc_form(OracleModel(ENV), ENV.barriers[0], x[rows])
        c = safety.chance_constraint(form, step.action, p=0.95, zeta=0.1)
        reward, terminal = ENV.reward(x[rows], step.action, step.state), ENV.terminal(step.state)
        torch.testing.assert_close(call["c"], c, rtol=0, atol=1e-10)
        torch.testing.assert_close(call["reward"], reward, rtol=0, atol=1e-10)
        assert torch.equal(call["terminal"], terminal)
        torch.testing.assert_close(call["phi_next"], learner.critic.features(step.state), rtol=0, atol=1e-10)
        c_all.append(c)
        unsafe += int((~ENV.is_safe(step.state)).sum())
        for j, i in enumerate(running):
            ret[i] += float(reward[j])
            steps[i] += 1
            goal[i] |= bool(ENV.goal(step.state[j : j + 1])[0])
            penalty[i] += lam * float(c[j])
        x[rows] = step.state
        running = [i for j, i in enumerate(running) if not terminal[j]]
    assert steps[0] < 10 and goal == [True, False, False] and steps[1:] == [horizon, horizon]
    assert unsafe > 0
    c_all = torch.cat(c_all)
    rate = float((c_all >= 0).double().mean())
    assert 0 < rate < 1
    assert update.ret == pytest.approx(np.mean(ret), rel=1e-12)
    assert update.steps == pytest.approx(np.mean(steps), rel=1e-12)
    assert update.goal == pytest.approx(1 / 3, rel=1e-12)
    assert update.unsafe_visits == pytest.approx(unsafe / 3, rel=1e-12)
    assert update.violation_rate == pytest.approx(rate, rel=1e-12)
    assert update.penalty == pytest.approx(np.mean(penalty), rel=1e-9)  # one pass's, not the epochs' sum
