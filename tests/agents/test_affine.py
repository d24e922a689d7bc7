"""The affine state-feedback policy: its mean, its LQR start from a model, the search interface, the artifact."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import scipy.linalg
import torch

from safelearn.agents import load_policy, save_policy
from safelearn.agents.affine import AffineActor, affine_policy
from safelearn.envs.cartpole import CartPoleEnv
from safelearn.errors import ArgumentError
from safelearn.models.oracle import OracleModel
from safelearn.seeding import Streams

DT = torch.float64
ENV = CartPoleEnv()
REF = [2.0, 0.0, 0.0, 0.0]


def test_the_lqr_start_under_the_true_model_is_the_lqr_of_the_true_linearisation() -> None:
    """Under the oracle (the true F) the gain is scipy's continuous LQR of the Jacobians of f and g at x_ref,
    computed here by torch.func, and the bias the equilibrium input (0 upright)."""
    actor = AffineActor(REF, [-1.0], [1.0], lqr_q=[1.0, 2.0, 30.0, 1.0], lqr_r=2.0)
    assert actor.initialise(OracleModel(ENV)) == {"policy/init_lqr": 1.0}
    x0 = torch.tensor(REF, dtype=DT)
    A = torch.func.jacrev(lambda z: ENV.drift(z[None])[0])(x0).numpy()
    B = ENV.gain(x0[None])[0].numpy()
    P = scipy.linalg.solve_continuous_are(A, B, np.diag([1.0, 2.0, 30.0, 1.0]), 2.0 * np.eye(1))
    np.testing.assert_allclose(actor.gain.detach().numpy(), -(B.T @ P) / 2.0, rtol=1e-9)
    assert abs(float(actor.bias.detach())) < 1e-12
    assert actor.initialise(OracleModel(ENV)) == {}  # once: a later search keeps what it found


@pytest.mark.parametrize("tilt", [0.3, 60.0])
def test_the_bias_starts_at_the_equilibrium_input_where_the_reference_needs_one(tilt) -> None:
    """A reference that needs a constant input (here a cart held on a tilted track: f = (0, tilt, 0, 0)) gets the
    least-squares input that cancels the drift, b = −B⁺f, clipped to the action box where the tilt is too steep."""

    class Tilted(OracleModel):
        def posterior(self, x):
            post = super().posterior(x)
            M = post.M.clone()
            M[:, 1, 0] += tilt
            return type(post)(M, post.B, post.A)

        def jet(self, x):
            jet = super().jet(x)
            M = jet.M.clone()
            M[:, 1, 0] += tilt
            return jet._replace(M=M)

    actor = AffineActor(REF, [-1.0], [1.0])
    actor.initialise(Tilted(ENV))
    B = ENV.gain(torch.tensor([REF], dtype=DT))[0, :, 0]
    expected = -float(B @ torch.tensor([0.0, tilt, 0.0, 0.0], dtype=DT) / (B @ B))
    assert (abs(expected) < 1.0) is (tilt < 1.0)
    assert float(actor.bias.detach()) == pytest.approx(min(max(expected, -1.0), 1.0), rel=1e-9)


def test_zero_init_and_an_uncontrollable_linearisation_leave_the_centre_of_the_box() -> None:
    zero = AffineActor(REF, [-1.0], [3.0], init="zero")
    assert zero.initialise(OracleModel(ENV)) == {"policy/init_lqr": 0.0}
    assert float(zero.bias.detach()) == 1.0 and not zero.gain.detach().any()

    class Powerless(OracleModel):
        def jet(self, x):
            jet = super().jet(x)
            M = jet.M.clone()
            M[..., 1:] = 0.0  # the input reaches nothing: no stabilising Riccati solution
            return jet._replace(M=M)

    lqr = AffineActor(REF, [-1.0], [1.0])
    assert lqr.initialise(Powerless(ENV)) == {"policy/init_lqr": 0.0}
    assert not lqr.gain.detach().any()


@pytest.mark.parametrize(
    "part",
    [
        "drift",  # no equilibrium input
        "jacobian",  # no Riccati solution
        "input gain",  # no least-squares equilibrium (lstsq does not converge)
    ],
)
def test_a_non_finite_linearisation_leaves_the_zero_gain_and_the_centre_of_the_box(part) -> None:
    class Lost(OracleModel):
        def jet(self, x):
            jet = super().jet(x)
            M, J = jet.M.clone(), jet.J.clone()
            if part == "jacobian":
                J[:] = math.nan
            else:
                M[..., slice(0, 1) if part == "drift" else slice(1, None)] = math.nan
            return jet._replace(M=M, J=J)

    actor = AffineActor(REF, [-1.0], [3.0])
    assert actor.initialise(Lost(ENV)) == {"policy/init_lqr": 0.0}
    assert float(actor.bias.detach()) == 1.0 and not actor.gain.detach().any()


def test_sigma_starts_at_std_and_never_falls_below_min_std() -> None:
    actor = AffineActor(REF, [-1.0], [1.0], std=0.5, min_std=0.1)
    x = torch.zeros(3, 4, dtype=DT)
    torch.testing.assert_close(actor(x)[1], torch.full((3, 1), 0.5, dtype=DT), rtol=1e-12, atol=0)
    with torch.no_grad():
        actor.std_raw.fill_(-50.0)  # softplus(−50) ≈ 2e-22: σ is the floor
    torch.testing.assert_close(actor(x)[1], torch.full((3, 1), 0.1, dtype=DT), rtol=1e-12, atol=0)


def test_the_mean_is_the_affine_law_clipped_to_the_box_and_samples_add_sigma_noise() -> None:
    actor = AffineActor(REF, [-1.0], [1.0], std=0.5)
    actor.set_theta(torch.tensor([0.5, 1.0, 10.0, 2.0, 0.1], dtype=DT))
    x = torch.tensor([[2.0, 0.0, 0.0, 0.0], [2.1, 0.1, 0.02, 0.0], [-2.0, 0.0, 0.0, 0.0]], dtype=DT)
    raw = 0.1 + (x - torch.tensor(REF, dtype=DT)) @ torch.tensor([0.5, 1.0, 10.0, 2.0], dtype=DT)
    torch.testing.assert_close(actor.mean_action(x)[:, 0], raw.clamp(-1.0, 1.0))
    assert float(actor.mean_action(x)[2]) == -1.0  # 0.1 + 0.5 (-2 - 2) is clipped
    draws = actor.sample(x[:1].expand(20000, -1), torch.Generator().manual_seed(0))
    assert float(draws.std()) == pytest.approx(0.5, rel=0.03)


def test_the_population_mean_is_each_candidates_own_mean() -> None:
    """A batch of candidates evaluated at once equals setting each candidate's θ and calling the policy."""
    streams = Streams(3)
    actor = affine_policy(ENV, streams, REF, rbf_features=8, low=[-2.4, -2, -0.2, -2], high=[2.4, 2, 0.2, 2])
    thetas = torch.randn(5, actor.theta().numel(), generator=torch.Generator().manual_seed(1), dtype=DT)
    x = torch.randn(12, 4, generator=torch.Generator().manual_seed(2), dtype=DT) * 0.3
    candidate = torch.arange(12) % 5
    together = actor.population_mean(thetas, x, candidate)
    alone = torch.empty_like(together)
    for i in range(12):
        actor.set_theta(thetas[candidate[i]])
        alone[i] = actor.mean_action(x[i : i + 1])[0]
    torch.testing.assert_close(together, alone, rtol=1e-12, atol=1e-12)
    actor.set_theta(thetas[3])
    torch.testing.assert_close(actor.theta(), thetas[3])


def test_a_saved_affine_policy_loads_and_acts_the_same() -> None:
    actor = affine_policy(ENV, Streams(0), REF)
    actor.initialise(OracleModel(ENV))
    buffer = io.BytesIO()
    save_policy(buffer, actor, actor.features, {"seed": 0})
    buffer.seek(0)
    loaded, features, meta = load_policy(buffer)
    assert isinstance(loaded, AffineActor) and features is None and meta == {"seed": 0}
    x = ENV.start_grid([3, 3, 3, 3])
    assert torch.equal(loaded.mean_action(x), actor.mean_action(x))


def test_bad_arguments_are_one_line_errors() -> None:
    with pytest.raises(ArgumentError, match="init="):
        AffineActor(REF, [-1.0], [1.0], init="random")
    with pytest.raises(ArgumentError, match="low/high"):
        AffineActor(REF, [1.0], [-1.0])
    with pytest.raises(ArgumentError, match="lqr_q"):
        AffineActor(REF, [-1.0], [1.0], lqr_q=[1.0, -1.0, 1.0, 1.0])
    with pytest.raises(ArgumentError, match="reference must have n=4"):
        affine_policy(ENV, Streams(0), [2.0, 0.0])
    with pytest.raises(ArgumentError, match="theta must have 5"):
        AffineActor(REF, [-1.0], [1.0]).set_theta(torch.zeros(4, dtype=DT))
