"""Two inputs (m = 2) on the planar quadrotor: the affine policy (its LQR start, its population of means, its
artifact), the thesis's RBF actor with two heads, and CMA-ES over two output heads (the chance constraint of three
barriers at every model step against a hand computation, a search that holds the goal from every start)."""

from __future__ import annotations

import functools
import io

import numpy as np
import pytest
import scipy.linalg
import torch

from safelearn.agents import load_policy, save_policy
from safelearn.agents.affine import AffineActor, affine_policy
from safelearn.agents.episodes import evaluate_policy
from safelearn.agents.optimizers.cma import CMAPolicySearch
from safelearn.agents.policy import rbf_policy
from safelearn.agents.sources import LearnedModel
from safelearn.chance import ChanceConstraint
from safelearn.envs.quadrotor2d import Quadrotor2DEnv
from safelearn.models.oracle import OracleModel
from safelearn.models.rollout import true_rollout
from safelearn.seeding import Streams

DT = torch.float64
ENV = Quadrotor2DEnv()
REF = [1.0, 0.0, 0.2, 0.0, 0.0, 0.0]  # hover at the target
CONSTRAINT = ChanceConstraint(0.95, 0.1)
POLICY = functools.partial(
    affine_policy, reference=REF, lqr_q=[1.0] * 6, lqr_r=20.0
)  # conf/env/quadrotor2d.yaml


def test_the_lqr_start_under_the_true_model_hovers_with_both_rotors() -> None:
    """Under the oracle the bias is the hover input u_i = mg/T_max − 1 on both rotors (the least-squares
    equilibrium of a 6 × 2 B) and the gain (2, 6) scipy's LQR of the true linearisation at that input, by
    autograd: about hover ẍ ≈ gθ, the tilted hover thrust, of which the drift alone holds 2a = T_max/m < g."""
    actor = AffineActor(REF, [-1.0, -1.0], [1.0, 1.0], lqr_q=[1.0] * 6, lqr_r=20.0)
    assert actor.initialise(OracleModel(ENV)) == {"policy/init_lqr": 1.0}
    hover = torch.full((2,), 0.027 * 9.81 / 0.2 - 1.0, dtype=DT)
    torch.testing.assert_close(actor.bias.detach(), hover)
    x0 = torch.tensor(REF, dtype=DT)
    A = torch.func.jacrev(lambda z: ENV.drift(z[None])[0] + ENV.gain(z[None])[0] @ hover)(x0).numpy()
    assert A[1, 4] == pytest.approx(9.81, rel=1e-12)  # the closed form
    B = ENV.gain(x0[None])[0].numpy()
    P = scipy.linalg.solve_continuous_are(A, B, np.eye(6), 20.0 * np.eye(2))
    np.testing.assert_allclose(actor.gain.detach().numpy(), -(B.T @ P) / 20.0, rtol=1e-9)
    assert actor.theta().shape == (2 * (6 + 1),)  # θ = [vec K, b]


def test_the_population_mean_gives_each_row_its_own_candidates_two_outputs_clipped() -> None:
    actor = POLICY(ENV, Streams(0))
    gen = torch.Generator().manual_seed(0)
    thetas = torch.randn(5, 14, generator=gen, dtype=DT)
    x = torch.rand(12, 6, generator=gen, dtype=DT)
    candidate = torch.arange(12) % 5
    means = actor.population_mean(thetas, x, candidate)
    assert means.shape == (12, 2) and (means.abs() <= 1.0).all() and (means.abs() == 1.0).any()
    for i in range(12):
        K, b = thetas[candidate[i], :12].reshape(2, 6), thetas[candidate[i], 12:]
        expected = torch.clamp(b + K @ (x[i] - torch.tensor(REF, dtype=DT)), -1.0, 1.0)
        torch.testing.assert_close(means[i], expected)
        actor.set_theta(thetas[candidate[i]])
        torch.testing.assert_close(actor.mean_action(x[i : i + 1])[0], expected)


def test_a_saved_two_output_policy_loads_and_acts_the_same() -> None:
    actor = POLICY(ENV, Streams(0))
    actor.initialise(OracleModel(ENV))
    buffer = io.BytesIO()
    save_policy(buffer, actor, None, {"seed": 0})
    buffer.seek(0)
    loaded, features, meta = load_policy(buffer)
    assert isinstance(loaded, AffineActor) and loaded.m == 2 and features is None and meta == {"seed": 0}
    x = ENV.start_grid([2] * 6, centre=True)
    torch.testing.assert_close(loaded.mean_action(x), actor.mean_action(x), rtol=0, atol=0)
    torch.testing.assert_close(loaded.theta(), actor.theta(), rtol=0, atol=0)


def search(**kwargs) -> CMAPolicySearch:
    options = {"popsize": 6, "generations": 2, "starts": 2, "horizon": 30, "sigma0": 0.05} | kwargs
    return CMAPolicySearch(ENV, Streams(0), POLICY, **options)


def test_the_chance_constraint_of_three_barriers_counts_every_model_step_for_two_inputs() -> None:
    """Under the oracle the search's violation is Σ_t Σ_j max(c_j, 0) over the floor and both tilt barriers
    along the true trajectory of each candidate, and feasibility c_j < 0 at every step."""
    opt = search()
    opt.policy.initialise(OracleModel(ENV))
    theta = opt.theta()
    tilted = theta.clone()
    tilted[12:] += torch.tensor([-0.3, 0.3], dtype=DT)  # a constant differential thrust: it tilts right away
    x0 = ENV.start_grid([2] * 6)[:2]
    src = LearnedModel(ENV, OracleModel(ENV), 30, Streams(0).numpy("rollout_starts"))
    scores = opt._scores(src, CONSTRAINT, torch.stack([theta, tilted]), x0)
    for i, candidate in enumerate((theta, tilted)):
        opt.set_theta(candidate)
        roll = true_rollout(ENV, opt.policy.mean_action, x0, 30)  # the oracle model is the true system
        c = CONSTRAINT.values_each(
            OracleModel(ENV), ENV.barriers, roll.states[:-1][roll.alive], roll.actions[roll.alive]
        )
        assert c.shape[1] == 3
        torch.testing.assert_close(scores.violation[i], c.clamp_min(0).sum())
        assert bool(scores.feasible[i]) == bool((c < 0).all())
    assert bool(scores.feasible[0]) and not bool(scores.feasible[1])


@pytest.mark.slow
def test_cma_es_over_two_output_heads_holds_the_goal_from_every_start() -> None:
    """A short search on the oracle from the box's 64 corners (and one draw), under the joint chance constraint,
    ends feasible with a policy that succeeds safely on the true system from all 65 starts."""
    opt = search(generations=2, popsize=4, starts=1, corners=True, horizon=None, constraint="chance")
    src = LearnedModel(ENV, OracleModel(ENV), 250, Streams(0).numpy("rollout_starts"))
    out = opt.improve(src, CONSTRAINT)
    assert out["policy/init_lqr"] == 1.0 and out["policy/feasible"] == 1.0 and len(opt.history) == 2
    result = evaluate_policy(ENV, opt.policy, ENV.start_grid([2] * 6, centre=True), 250, hold=50)
    assert len(result.returns) == 65 and result.safe_success()


def test_the_thesis_actor_with_two_outputs_searches_saves_and_loads() -> None:
    """The RBF actor (Table 4.1) on the quadrotor: θ = [vec W_μ, b_μ] of two heads, the population of means equal
    to each candidate's own mean, sampling in R², and the artifact round trip."""
    actor = rbf_policy(
        ENV, Streams(0), low=[-0.5, -2, 0.1, -2, -0.5, -5], high=[1.5, 2, 1.5, 2, 0.5, 5], samples=200
    )
    D = actor.features.n_components
    assert actor.m == 2 and actor.theta().shape == (2 * (D + 1),)
    gen = torch.Generator().manual_seed(1)
    thetas = 0.1 * torch.randn(3, 2 * (D + 1), generator=gen, dtype=DT)
    x = ENV.start_grid([2] * 6, centre=True)[::8]  # (9, 6)
    candidate = torch.arange(9) % 3
    means = actor.population_mean(thetas, x, candidate)
    for c in range(3):
        actor.set_theta(thetas[c])
        torch.testing.assert_close(means[candidate == c], actor.mean_action(x[candidate == c]))
    assert actor.sample(x, gen).shape == (9, 2)
    buffer = io.BytesIO()
    save_policy(buffer, actor, actor.features, {"seed": 0})
    buffer.seek(0)
    loaded, features, _ = load_policy(buffer)
    assert loaded.m == 2 and features is not None
    torch.testing.assert_close(loaded.mean_action(x), actor.mean_action(x), rtol=0, atol=0)
