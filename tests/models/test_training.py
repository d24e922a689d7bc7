"""Training as a MAP problem solved to convergence: a finite optimum, stationarity, warm starts, fail-safes."""

import math

import pytest
import torch

from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.models import MatrixVariateGP
from safelearn.models.hyperparameters import NOISE_FLOOR

DT = torch.float64


def car_transitions(k: int, seed: int = 0):
    """Noise-free Euler transitions of Mountain Car, uniform in the README's box [-1.1, 0] × [-0.06, 0.06]."""
    gen = torch.Generator().manual_seed(seed)
    env = MountainCarEnv()
    X = torch.tensor([-1.1, -0.06], dtype=DT) + torch.tensor([1.1, 0.12], dtype=DT) * torch.rand(
        k, 2, generator=gen, dtype=DT
    )
    U = 2 * torch.rand(k, 1, generator=gen, dtype=DT) - 1
    return env, X, U, env.xdot(X, U)


def objective_and_gradient(gp: MatrixVariateGP) -> tuple[float, float]:
    """J = (log p(Y) + Σ log p(θ)) / (kn) at the model's hyperparameters and max |∂J/∂θ_raw|, by autograd."""
    X, U, Xdot = gp.X_train, gp.U_train, gp.Xdot_train
    Ubar, Y = gp._targets(X, U, Xdot)
    gp.hyper.zero_grad()
    value = (gp._log_marginal_likelihood(X, Ubar, Y) + gp.hyper.log_prior()) / (len(X) * gp.n)
    value.backward()
    grad = max(float(p.grad.abs().max()) for p in gp.hyper.parameters() if p.grad is not None)
    return float(value.detach()), grad


def coverage(gp: MatrixVariateGP, env, low, high) -> float:
    """Share of the entries of vec F on a grid inside the data box within 1.96 posterior sd of the mean."""
    axes = [
        torch.linspace(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), 25, dtype=DT)
        for lo, hi in zip(low, high, strict=True)
    ]
    grid = torch.cartesian_prod(*axes)
    post = gp.posterior(grid)
    err = (env.dynamics(grid) - post.M).mT.reshape(len(grid), -1)
    sd = torch.stack([torch.kron(B, post.A).diagonal() for B in post.B]).clamp_min(0).sqrt()
    return float((err.abs() <= 1.96 * sd).double().mean())


@pytest.fixture(scope="module")
def car_fit():
    env, X, U, Xdot = car_transitions(300)
    return env, MatrixVariateGP(2, 1).fit(X, U, Xdot)


def test_the_map_optimum_on_noise_free_data_is_finite_and_calibrated(car_fit):
    """Noise-free finite differences: σ² sits on its floor with ∂J/∂σ² < 0 there (the active constraint, not
    a run-off), the lengthscales are a few data spreads, B̄ has the data's signal scale, and the posterior is
    not overconfident: 95% intervals cover the true F on a grid inside the data."""
    env, gp = car_fit
    info = gp.fit_info
    assert info.converged and not info.stopped_early and info.iterations < 100, info
    assert gp.noise == pytest.approx(NOISE_FLOOR, rel=1e-6)
    gp.hyper.zero_grad()
    X, U, Xdot = gp.X_train, gp.U_train, gp.Xdot_train
    (-gp._log_marginal_likelihood(X, *gp._targets(X, U, Xdot))).backward()
    assert float(gp.hyper.raw_noise.grad) > 0  # −J grows with σ²: the data want less noise than the floor
    spreads = gp.lengthscale / X.std(0)
    assert torch.all((spreads > 0.3) & (spreads < 30)), spreads
    Ubar = torch.cat([torch.ones(len(U), 1, dtype=DT), U], 1)
    signal = float(((Ubar @ gp.Bbar) * Ubar).sum(1).mean())  # mean ūᵀB̄ū: the units σ² is measured in
    assert signal == pytest.approx(1.0, rel=0.2)
    assert coverage(gp, env, [-1.1, -0.06], [0.0, 0.06]) >= 0.95


def test_lbfgs_reaches_a_stationary_point_not_below_the_adam_budget(car_fit):
    _, gp = car_fit
    value, grad = objective_and_gradient(gp)
    assert grad < 1e-4
    assert gp.fit_info.grad_norm == pytest.approx(grad, rel=1e-6, abs=1e-12)
    adam = MatrixVariateGP(2, 1, iterations=200, optimizer="adam", lr=0.1, warm_start=False)
    adam.fit(gp.X_train, gp.U_train, gp.Xdot_train)
    adam_value, adam_grad = objective_and_gradient(adam)
    assert value >= adam_value - 1e-9, (value, adam_value)
    assert adam_grad > 10 * grad  # the fixed budget stops far from stationarity
    assert gp.fit_info.evaluations < 100 < 200  # and took more evaluations of J


def test_a_warm_refit_on_the_same_data_converges_at_once_to_the_same_optimum(car_fit):
    _, fitted = car_fit
    X, U, Xdot = fitted.X_train, fitted.U_train, fitted.Xdot_train
    gp = MatrixVariateGP(2, 1).fit(X, U, Xdot)
    before = (gp.lengthscale, gp.A, gp.Bbar, gp.noise, gp.fit_info.mll_final)
    again = gp.fit(X, U, Xdot).fit_info
    assert again.converged and again.iterations <= 2 and again.evaluations <= 4, again
    assert again.mll_initial == pytest.approx(before[4], rel=1e-9)  # the same model in new units
    assert again.mll_final == pytest.approx(before[4], rel=1e-9)
    torch.testing.assert_close(gp.lengthscale, before[0], rtol=1e-4, atol=0)
    torch.testing.assert_close(gp.A, before[1], rtol=1e-3, atol=1e-3 * float(before[1].abs().max()))
    assert gp.noise == pytest.approx(before[3], rel=1e-6)


def test_a_warm_refit_on_grown_data_is_cheaper_than_a_cold_fit_and_as_good():
    _, X, U, Xdot = car_transitions(400, seed=1)
    warm = MatrixVariateGP(2, 1).fit(X[:300], U[:300], Xdot[:300])
    warm.fit(X, U, Xdot)
    cold = MatrixVariateGP(2, 1).fit(X, U, Xdot)
    assert warm.fit_info.converged and cold.fit_info.converged
    assert warm.fit_info.evaluations < cold.fit_info.evaluations, (warm.fit_info, cold.fit_info)
    assert warm.fit_info.grad_norm < 1e-4
    # log p(Y) is multimodal: the warm fit may end in the optimum next to the last one, not the cold fit's
    assert warm.fit_info.mll_final == pytest.approx(cold.fit_info.mll_final, abs=0.05)
    first = MatrixVariateGP(2, 1, warm_start=False).fit(X[:300], U[:300], Xdot[:300])
    assert first.fit(X, U, Xdot).fit_info.mll_initial == pytest.approx(
        cold.fit_info.mll_initial
    )  # cold again


def test_noisy_data_release_the_noise_from_its_floor():
    """With 10% noise on ẋ the floor is not optimal (∂J/∂σ² > 0 there): training restarts with σ² free and
    ends well above the floor, at a better objective than the interpolating fit with σ² held on the floor."""
    gen = torch.Generator().manual_seed(0)
    env = PendulumEnv()
    X = torch.rand(150, 2, generator=gen, dtype=DT) * torch.tensor([2 * math.pi - 0.8, 6.0], dtype=DT)
    X = X + torch.tensor([0.4, -3.0], dtype=DT)
    U = (2 * torch.rand(150, 1, generator=gen, dtype=DT) - 1) * env.u_max
    Xdot = env.xdot(X, U)
    Xdot = Xdot + 0.1 * Xdot.abs().mean(0) * torch.randn(150, 2, generator=gen, dtype=DT)
    gp = MatrixVariateGP(2, 1).fit(X, U, Xdot)
    assert gp.fit_info.converged and gp.noise > 100 * NOISE_FLOOR, (gp.noise, gp.fit_info)
    held = MatrixVariateGP(2, 1)
    held.hyper.raw_noise.requires_grad_(False)  # σ² stays on the floor where it starts
    held.fit(X, U, Xdot)
    assert held.noise == pytest.approx(NOISE_FLOOR, rel=1e-6)
    assert objective_and_gradient(gp)[0] > objective_and_gradient(held)[0] + 0.1


def test_a_non_finite_objective_midway_keeps_the_best_iterate(monkeypatch):
    _, X, U, Xdot = car_transitions(60)
    gp = MatrixVariateGP(2, 1)
    calls = {"n": 0}
    real = gp.hyper.log_prior

    def log_prior():
        calls["n"] += 1
        return real() * math.nan if calls["n"] == 8 else real()

    monkeypatch.setattr(gp.hyper, "log_prior", log_prior)
    gp.fit(X, U, Xdot)
    info = gp.fit_info
    assert info.stopped_early and not info.failed and not info.converged
    assert 1 <= info.iterations < 20 and math.isfinite(info.mll_final)
    assert info.mll_final > info.mll_initial  # the best iterate before the failure, not the start
    value, _ = objective_and_gradient(gp)
    assert math.isfinite(value)
    assert torch.isfinite(gp.posterior(X[:3]).B).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(noise_floor=0.0), "noise_floor must be positive"),
        (dict(tolerance_grad=-1.0), "tolerance_grad must be positive"),
        (dict(lengthscale_prior="flat"), "lengthscale_prior must be a gpytorch Prior"),
    ],
)
def test_bad_training_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MatrixVariateGP(2, 1, **kwargs)


def test_the_noise_floor_is_a_constructor_argument():
    _, X, U, Xdot = car_transitions(80)
    gp = MatrixVariateGP(2, 1, noise_floor=1e-4).fit(X, U, Xdot)
    assert gp.noise == pytest.approx(1e-4, rel=1e-6)
    with pytest.raises(ValueError, match=r"noise must be finite and > 0\.0001"):
        gp.set_hyperparameters(gp.lengthscale, gp.A, gp.Bbar, 1e-5)


def test_a_fit_that_reaches_the_iteration_cap_is_not_converged():
    _, X, U, Xdot = car_transitions(60, seed=2)
    gp = MatrixVariateGP(2, 1, iterations=2).fit(X, U, Xdot)
    assert gp.fit_info.iterations == 2 and not gp.fit_info.converged
