"""Hyperparameters in units of the data: exact round trips, an unchanged model under standardisation."""

import pytest
import torch

from safelearn.models import MatrixVariateGP

DT = torch.float64


def problem(seed: int = 0):
    """Transitions with very different scales per coordinate (as Mountain Car's x1 ~ 1, v ~ 0.01)."""
    gen = torch.Generator().manual_seed(seed)
    X = torch.rand(40, 2, generator=gen, dtype=DT) * torch.tensor([1.0, 0.05], dtype=DT)
    U = 3.0 * torch.rand(40, 1, generator=gen, dtype=DT) + 1.0  # not centred: ū has correlated coordinates
    Xdot = torch.stack([X[:, 1], -0.0025 * torch.cos(3 * X[:, 0]) + 0.0015 * U[:, 0]], 1)
    hyper = dict(
        lengthscale=torch.tensor([0.4, 0.02], dtype=DT),
        A=torch.tensor([[3e-4, 1e-5], [1e-5, 2e-6]], dtype=DT),
        Bbar=torch.tensor([[2.0, 0.3], [0.3, 0.5]], dtype=DT),
        noise=1e-3,
    )
    return X, U, Xdot, hyper


def test_standardise_leaves_the_model_unchanged_and_sets_the_signal_scale():
    X, U, Xdot, hyper = problem()
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
    probe = X[:5] + 0.01
    before, mll = gp.jet(probe), gp.log_marginal_likelihood()
    Ubar, Y = gp._targets(X, U, Xdot)
    gp.hyper.standardise(X, Ubar, Y)
    gp._refresh()
    after = gp.jet(probe)
    for name in ("M", "J"):  # the mean is unchanged, each covariance factor only up to (B, A) -> (B/c, cA)
        torch.testing.assert_close(getattr(after, name), getattr(before, name), rtol=1e-8, atol=1e-14)
    for name in ("B", "g", "beta12", "G"):
        torch.testing.assert_close(
            getattr(after, name) * after.A[0, 0], getattr(before, name) * before.A[0, 0]
        )
    u = U[:5]
    for a, b in zip(
        gp.predict(probe, u),
        MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot).predict(probe, u),
        strict=True,
    ):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-14)
    torch.testing.assert_close(gp.log_marginal_likelihood(), mll, rtol=1e-12, atol=0)
    h = gp.hyper
    torch.testing.assert_close(h.x_scale, X.std(0))
    assert float(h.b_trace) == pytest.approx(1.0)  # tr B̄' = 1: σ² is now a noise-to-signal ratio
    c = float((hyper["Bbar"].diagonal() * Ubar.square().mean(0)).sum())  # tr B̄' before: (B̄, σ², A) / c
    assert gp.noise == pytest.approx(hyper["noise"] / c)


def test_set_round_trips_under_any_units():
    X, U, Xdot, hyper = problem(1)
    gp = MatrixVariateGP(2, 1)
    gp.hyper.standardise(X, *gp._targets(X, U, Xdot))  # units far from 1
    gp.set_hyperparameters(**hyper)
    torch.testing.assert_close(gp.lengthscale, hyper["lengthscale"])
    torch.testing.assert_close(gp.A, hyper["A"])
    torch.testing.assert_close(gp.Bbar, hyper["Bbar"])
    assert gp.noise == pytest.approx(hyper["noise"])


def test_initialise_starts_in_the_units_of_the_data_on_the_noise_floor():
    X, U, Xdot, _ = problem(2)
    gp = MatrixVariateGP(2, 1, noise_floor=1e-5)
    gp.hyper.initialise(X, *gp._targets(X, U, Xdot))
    h = gp.hyper
    torch.testing.assert_close(h.kernel.lengthscale.detach().reshape(-1), torch.full((2,), 2.0, dtype=DT))
    torch.testing.assert_close(h.lengthscale.detach(), 2 * X.std(0))
    assert h.noise_at_floor() and float(h.noise.detach()) == pytest.approx(1e-5)
    assert float(h.b_trace) == pytest.approx(1.0)
