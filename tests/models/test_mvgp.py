"""MatrixVariateGP: dense references, finite differences of every jet term, the prior limit, learning."""

import math

import pytest
import torch
from gpytorch.constraints import GreaterThan
from gpytorch.priors import GammaPrior

from safelearn.envs import PendulumEnv
from safelearn.envs.quadrotor2d import Quadrotor2DEnv
from safelearn.models import DynamicsModel, MatrixVariateGP, OracleModel, posterior
from safelearn.models.selection import greedy_variance_indices

DT = torch.float64


def spd(size: int, gen: torch.Generator) -> torch.Tensor:
    w = torch.randn(size, size, dtype=DT, generator=gen)
    return w @ w.T / size + 0.3 * torch.eye(size, dtype=DT)


def nominal_mean(n: int, m: int):
    """A smooth, non-trivial prior mean M0: (b, n) -> (b, n, 1+m)."""

    def M0(x: torch.Tensor) -> torch.Tensor:
        drift = 0.5 * torch.sin(x) + 0.1 * x.roll(1, dims=1) * x
        gains = [0.2 * (j + 1) * torch.cos(x) for j in range(m)]
        return torch.stack([drift, *gains], dim=-1)

    return M0


def tiny_problem(n: int, m: int, k: int = 6, seed: int = 0, prior_mean=True):
    gen = torch.Generator().manual_seed(seed)
    X = torch.rand(k, n, dtype=DT, generator=gen) * 2 - 1
    U = torch.rand(k, m, dtype=DT, generator=gen) * 2 - 1
    Xdot = torch.randn(k, n, dtype=DT, generator=gen)
    hyper = dict(
        lengthscale=0.6 + torch.rand(n, dtype=DT, generator=gen),
        A=spd(n, gen),
        Bbar=spd(1 + m, gen),
        noise=0.05,
        prior_mean=nominal_mean(n, m) if prior_mean else None,
    )
    Z = torch.rand(4, n, dtype=DT, generator=gen) * 2 - 1
    return X, U, Xdot, hyper, Z


def rbf(x1: torch.Tensor, x2: torch.Tensor, ell: torch.Tensor) -> torch.Tensor:
    d = (x1[:, None, :] - x2[None, :, :]) / ell
    return torch.exp(-0.5 * d.square().sum(-1))


def dense_joint(X, U, Xdot, Z, hyper):
    """Joint Gaussian of vec F (column stacking) at [X; Z] and the observations, from the definitions.

    Returns the posterior mean (q, n·c) and covariance (q·n·c, q·n·c) of vec F at Z, and the log density of
    the observations (vec of the rows of Xdot).
    """
    n, m = X.shape[1], U.shape[1]
    c, k, q = 1 + m, X.shape[0], Z.shape[0]
    pts = torch.cat([X, Z])
    Sigma = torch.kron(rbf(pts, pts, hyper["lengthscale"]), torch.kron(hyper["Bbar"], hyper["A"]))
    M0 = hyper["prior_mean"] or (lambda x: torch.zeros(x.shape[0], n, c, dtype=DT))
    mu = M0(pts).mT.reshape(-1)  # vec F(p) = [F[:, 0]; F[:, 1]; ...] point by point
    Ubar = torch.cat([torch.ones(k, 1, dtype=DT), U], dim=1)
    H = torch.zeros(k * n, (k + q) * n * c, dtype=DT)
    for i in range(k):  # ẋ_i = (ū_iᵀ ⊗ I_n) vec F(x_i) + ε_i
        H[i * n : (i + 1) * n, i * n * c : (i + 1) * n * c] = torch.kron(
            Ubar[i : i + 1], torch.eye(n, dtype=DT)
        )
    S = H @ Sigma @ H.T + torch.kron(torch.eye(k, dtype=DT), hyper["noise"] * hyper["A"])
    obs = Xdot.reshape(-1)
    gain = Sigma @ H.T @ torch.linalg.inv(S)
    mean = mu + gain @ (obs - H @ mu)
    cov = Sigma - gain @ H @ Sigma
    test = slice(k * n * c, None)
    log_density = torch.distributions.MultivariateNormal(H @ mu, S).log_prob(obs)
    return mean[test].reshape(q, n * c), cov[test, test], log_density


def vec_cols(M: torch.Tensor) -> torch.Tensor:
    """(b, n, c) -> (b, n·c), column stacking."""
    return M.mT.reshape(M.shape[0], -1)


@pytest.mark.parametrize(("n", "m", "k"), [(2, 1, 6), (3, 2, 6), (2, 1, 150)])  # k = 150: several GEMM blocks
def test_posterior_and_likelihood_match_dense_reference(n, m, k):
    X, U, Xdot, hyper, Z = tiny_problem(n, m, k=k)
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
    mean, cov, log_density = dense_joint(X, U, Xdot, Z, hyper)
    post = gp.posterior(Z)
    nc = n * (1 + m)
    torch.testing.assert_close(vec_cols(post.M), mean, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(gp.jet(Z).B, post.B)
    cross = gp.cross_covariance(Z, Z)  # (q, q, c, c)
    for p in range(len(Z)):
        torch.testing.assert_close(
            torch.kron(post.B[p], post.A), cov[p * nc : (p + 1) * nc, p * nc : (p + 1) * nc]
        )
        for r in range(len(Z)):
            block = cov[p * nc : (p + 1) * nc, r * nc : (r + 1) * nc]
            torch.testing.assert_close(torch.kron(cross[p, r], post.A), block, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(gp.log_marginal_likelihood(), log_density, rtol=1e-10, atol=1e-10)
    # predict: F(x)ū ~ N(Mū, (ūᵀBū)A)
    u = torch.randn(len(Z), m, dtype=DT, generator=torch.Generator().manual_seed(1))
    ubar = torch.cat([torch.ones(len(Z), 1, dtype=DT), u], dim=1)
    mu_pred, cov_pred = gp.predict(Z, u)
    torch.testing.assert_close(mu_pred, (post.M @ ubar[:, :, None]).squeeze(-1))
    for p in range(len(Z)):
        obs = torch.kron(ubar[p : p + 1], torch.eye(n, dtype=DT))
        torch.testing.assert_close(
            cov_pred[p], obs @ cov[p * nc : (p + 1) * nc, p * nc : (p + 1) * nc] @ obs.T
        )


def central_jet(gp: DynamicsModel, x: torch.Tensor, eps: float):
    """J, g, beta12, G of one state x (n,) by central differences of posterior / cross_covariance."""
    n = x.shape[0]
    E = eps * torch.eye(n, dtype=DT)
    xr = x[None]

    def beta_block(y, z):  # e0ᵀ B_k(y, z) with y (a, n), z (1, n): (a, c)
        return gp.cross_covariance(y, z)[:, 0, 0, :]

    J = (gp.posterior(xr + E).M[:, :, 0] - gp.posterior(xr - E).M[:, :, 0]).T / (2 * eps)  # (n, n)
    G = (beta_block(xr + E, xr) - beta_block(xr - E, xr)) / (2 * eps)  # (n, c): differentiate the y slot only
    beta12 = torch.empty(n, n, dtype=DT)
    for d in range(n):
        for e in range(n):
            yp, ym = xr + E[d], xr - E[d]
            zp, zm = xr + E[e], xr - E[e]
            num = beta_block(yp, zp) - beta_block(yp, zm) - beta_block(ym, zp) + beta_block(ym, zm)
            beta12[d, e] = num[0, 0] / (4 * eps**2)
    return J, G[:, 0], beta12, G


def assert_jet_matches_fd(gp, xs, eps, rtol, atol):
    jet = gp.jet(xs)
    post = gp.posterior(xs)
    torch.testing.assert_close(jet.M, post.M)
    torch.testing.assert_close(jet.B, post.B)
    torch.testing.assert_close(jet.A, post.A)
    for b in range(len(xs)):
        J, g, beta12, G = central_jet(gp, xs[b], eps)
        torch.testing.assert_close(jet.J[b], J, rtol=rtol, atol=atol)
        torch.testing.assert_close(jet.g[b], g, rtol=rtol, atol=atol)
        torch.testing.assert_close(jet.beta12[b], beta12, rtol=rtol, atol=atol)
        torch.testing.assert_close(jet.G[b], G, rtol=rtol, atol=atol)


@pytest.mark.parametrize(("n", "m", "prior_mean"), [(2, 1, True), (3, 2, True), (2, 1, False)])
def test_jet_matches_finite_differences(n, m, prior_mean):
    X, U, Xdot, hyper, Z = tiny_problem(n, m, prior_mean=prior_mean)
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
    xs = torch.cat([Z, X[:2] + 1e-3])  # also next to the data, where the variance nearly vanishes
    assert_jet_matches_fd(gp, xs, eps=1e-4, rtol=1e-5, atol=1e-7)
    assert (gp.jet(xs).g.abs() > 1e-3).any()  # the derivative terms are not trivially zero


def test_jet_matches_finite_differences_on_trained_model(pendulum_gp):
    gp, _ = pendulum_gp
    xs = torch.tensor([[2.0, 0.3], [3.5, -1.5], [math.pi, 0.0]], dtype=DT)
    scale = gp.Bbar[0, 0] / gp.lengthscale.min() ** 2  # beta12's prior scale
    assert_jet_matches_fd(gp, xs, eps=1e-3, rtol=1e-3, atol=1e-6 * float(scale))


def test_prior_limit_without_data():
    n, m = 3, 2
    _, _, _, hyper, Z = tiny_problem(n, m)
    gp = MatrixVariateGP.from_hyperparameters(**hyper)
    assert gp.num_points == 0
    jet = gp.jet(Z)
    M0 = hyper["prior_mean"](Z)
    torch.testing.assert_close(jet.M, M0)
    torch.testing.assert_close(jet.B, hyper["Bbar"].expand(len(Z), -1, -1))
    torch.testing.assert_close(jet.g, torch.zeros(len(Z), n, dtype=DT))
    torch.testing.assert_close(jet.G, torch.zeros(len(Z), n, 1 + m, dtype=DT))
    beta12 = hyper["Bbar"][0, 0] * torch.diag(hyper["lengthscale"] ** -2)
    torch.testing.assert_close(jet.beta12, beta12.expand(len(Z), -1, -1))
    J0 = torch.func.vmap(torch.func.jacrev(lambda z: hyper["prior_mean"](z[None])[0, :, 0]))(Z)
    torch.testing.assert_close(jet.J, J0)
    kappa = rbf(Z, Z, hyper["lengthscale"])
    torch.testing.assert_close(gp.cross_covariance(Z, Z), kappa[:, :, None, None] * hyper["Bbar"])
    fresh = MatrixVariateGP(2, 1).posterior(torch.zeros(3, 2, dtype=DT))  # default hyperparameters
    torch.testing.assert_close(fresh.M, torch.zeros(3, 2, 2, dtype=DT))
    torch.testing.assert_close(fresh.B, torch.eye(2, dtype=DT).expand(3, -1, -1))
    with pytest.raises(ValueError, match="needs data"):
        gp.log_marginal_likelihood()


def test_max_points_keeps_the_newest():
    X, U, Xdot, hyper, Z = tiny_problem(2, 1, k=8)
    capped = MatrixVariateGP.from_hyperparameters(
        **hyper, X=X, U=U, Xdot=Xdot, max_points=5, selection="newest"
    )
    assert capped.num_points == 5
    torch.testing.assert_close(capped.X_train, X[-5:])
    torch.testing.assert_close(capped.U_train, U[-5:])
    torch.testing.assert_close(capped.Xdot_train, Xdot[-5:])
    newest = MatrixVariateGP.from_hyperparameters(**hyper, X=X[-5:], U=U[-5:], Xdot=Xdot[-5:])
    torch.testing.assert_close(capped.jet(Z).beta12, newest.jet(Z).beta12)
    torch.testing.assert_close(capped.posterior(Z).M, newest.posterior(Z).M)


def test_chunked_batches_agree():
    X, U, Xdot, hyper, Z = tiny_problem(3, 2)
    whole = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
    chunked = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot, chunk_elements=7)
    for a, b in zip(whole.jet(Z), chunked.jet(Z), strict=True):
        torch.testing.assert_close(a, b)
    for a, b in zip(whole.posterior(Z), chunked.posterior(Z), strict=True):
        torch.testing.assert_close(a, b)


def test_few_states_by_triangular_solve_agree_with_the_cached_gemm(monkeypatch):
    """Up to posterior._SMALL states the jet and posterior solve with L; the GEMM with H gives the same."""
    X, U, Xdot, hyper, Z = tiny_problem(3, 2)
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
    assert 1 < Z.shape[0] <= posterior._SMALL
    solved = (gp.jet(Z), gp.posterior(Z), gp.jet(Z[:1]))
    monkeypatch.setattr(posterior, "_SMALL", 0)
    for a, b in zip(
        [*solved[0], *solved[1], *solved[2]], [*gp.jet(Z), *gp.posterior(Z), *gp.jet(Z[:1])], strict=True
    ):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_from_hyperparameters_round_trip():
    _, _, _, hyper, _ = tiny_problem(3, 2)
    gp = MatrixVariateGP.from_hyperparameters(**hyper)
    torch.testing.assert_close(gp.lengthscale, hyper["lengthscale"])
    torch.testing.assert_close(gp.A, hyper["A"])
    torch.testing.assert_close(gp.Bbar, hyper["Bbar"])
    assert gp.noise == pytest.approx(hyper["noise"])
    assert (gp.n, gp.m, gp.outputscale) == (3, 2, 1.0)


def random_transitions(k: int, seed: int):
    """States uniform over θ ∈ [π/2, 3π/2], ω ∈ [−2, 2], u ∈ [−7.5, 7.5]; ẋ from the pendulum env."""
    gen = torch.Generator().manual_seed(seed)
    env = PendulumEnv()
    low, high = torch.tensor([math.pi / 2, -2.0], dtype=DT), torch.tensor([3 * math.pi / 2, 2.0], dtype=DT)
    X = low + (high - low) * torch.rand(k, 2, dtype=DT, generator=gen)
    U = 7.5 * (2 * torch.rand(k, 1, dtype=DT, generator=gen) - 1)
    Xdot = env.drift(X) + (env.gain(X) @ U[:, :, None]).squeeze(-1)
    return env, X, U, Xdot


@pytest.fixture(scope="module")
def pendulum_gp():
    env, X, U, Xdot = random_transitions(200, seed=0)
    return MatrixVariateGP(2, 1).fit(X, U, Xdot), env


def test_fit_increases_marginal_likelihood():
    _, X, U, Xdot = random_transitions(60, seed=1)
    untrained = MatrixVariateGP(2, 1, iterations=0).fit(X, U, Xdot)
    for optimizer, iterations in (("adam", 30), ("lbfgs", 10)):
        gp = MatrixVariateGP(2, 1, optimizer=optimizer, iterations=iterations).fit(X, U, Xdot)
        assert gp.fit_info.mll_initial == pytest.approx(untrained.fit_info.mll_final)
        assert gp.fit_info.mll_final > gp.fit_info.mll_initial + 0.5, (optimizer, gp.fit_info)
        assert float(gp.log_marginal_likelihood()) / (60 * 2) == pytest.approx(gp.fit_info.mll_final)
    prior = GammaPrior(2.0, 1.0)
    with_prior = MatrixVariateGP(2, 1, iterations=5, lengthscale_prior=prior, noise_prior=prior).fit(
        X, U, Xdot
    )
    assert with_prior.hyper.log_prior() != 0
    for warm_start in (True, False):  # warm: continue from the last fit; cold: restart from the data
        model = MatrixVariateGP(2, 1, iterations=5, warm_start=warm_start).fit(X, U, Xdot)
        first = model.fit_info
        second = model.fit(X, U, Xdot).fit_info
        assert second.mll_initial == pytest.approx(first.mll_final if warm_start else first.mll_initial)


def test_learns_pendulum_dynamics(pendulum_gp):
    """Mahalanobis-normalised RMSE of vec F and 95% coverage on a grid inside the data box."""
    gp, env = pendulum_gp
    theta = torch.linspace(math.pi / 2 + 0.1, 3 * math.pi / 2 - 0.1, 30, dtype=DT)
    omega = torch.linspace(-1.9, 1.9, 30, dtype=DT)
    grid = torch.cartesian_prod(theta, omega)
    F_true = torch.cat([env.drift(grid)[:, :, None], env.gain(grid)], dim=-1)
    post = gp.posterior(grid)
    err = vec_cols(F_true - post.M)  # (b, 4)
    Sigma = torch.stack([torch.kron(B, post.A) for B in post.B])
    Sigma = Sigma + 1e-10 * Sigma.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] * torch.eye(4, dtype=DT)
    maha = (err[:, None, :] @ torch.linalg.solve(Sigma, err[:, :, None])).squeeze() / 4
    nrmse = float(maha.mean().sqrt())
    inside = err.abs() <= 1.96 * Sigma.diagonal(dim1=-2, dim2=-1).sqrt()
    coverage = float(inside.double().mean())
    rmse = float(err.square().mean().sqrt())
    print(
        f"\npendulum MVGP (k=200): normalised RMSE {nrmse:.3f} (Dhiman et al. 0.66), "
        f"95% coverage {coverage:.3f}, "
        f"RMSE {rmse:.2e}, per entry coverage {inside.double().mean(0).tolist()}, fit {gp.fit_info}"
    )
    assert coverage >= 0.9
    assert nrmse < 2.0
    assert rmse < 0.05  # |F| ~ 10: the mean is accurate, not merely wide


def test_duplicate_points_with_tiny_noise_still_condition():
    X, U, Xdot, hyper, Z = tiny_problem(2, 1)
    hyper["noise"] = 1e-12
    gp = MatrixVariateGP.from_hyperparameters(
        **hyper,
        X=torch.cat([X, X]),
        U=torch.cat([U, U]),
        Xdot=torch.cat([Xdot, Xdot]),
        noise_constraint=GreaterThan(1e-15),
    )
    assert torch.isfinite(gp.jet(Z).beta12).all()


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("X", torch.zeros(0, 2, dtype=DT), "X is empty"),
        ("X", torch.zeros(6, 3, dtype=DT), r"X must have shape \(k, 2\)"),
        ("U", torch.zeros(6, dtype=DT), r"U must have shape \(k, 1\)"),
        ("Xdot", torch.zeros(5, 2, dtype=DT), "same number of rows"),
        ("Xdot", torch.full((6, 2), math.inf, dtype=DT), "Xdot must be finite"),
        ("U", torch.full((6, 1), math.nan, dtype=DT), "U must be finite"),
    ],
)
def test_bad_data_raises(field, value, match):
    X, U, Xdot, _, _ = tiny_problem(2, 1)
    data = {"X": X, "U": U, "Xdot": Xdot, field: value}
    gp = MatrixVariateGP(2, 1, iterations=1)
    with pytest.raises(ValueError, match=match):
        gp.fit(data["X"], data["U"], data["Xdot"])
    with pytest.raises(ValueError, match=match):
        gp.condition(data["X"], data["U"], data["Xdot"])


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("lengthscale", torch.tensor([1.0, -1.0]), "lengthscale must be positive"),
        ("lengthscale", torch.tensor([1.0, 1.0, 1.0]), r"lengthscale must have shape \(2,\)"),
        ("lengthscale", torch.tensor([1.0, math.nan]), "lengthscale must be finite"),
        ("A", torch.tensor([[1.0, 2.0], [2.0, 1.0]]), "A must be symmetric positive definite"),
        ("Bbar", torch.tensor([[1.0, 0.5], [0.0, 1.0]]), "Bbar must be symmetric positive definite"),
        ("noise", 0.0, "noise must be finite and >"),
        ("noise", math.inf, "noise must be finite and >"),
    ],
)
def test_bad_hyperparameters_raise(field, value, match):
    hyper = dict(lengthscale=torch.ones(2), A=torch.eye(2), Bbar=torch.eye(2), noise=0.1)
    hyper[field] = value
    with pytest.raises(ValueError, match=match):
        MatrixVariateGP.from_hyperparameters(**hyper)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(n=0, m=1), "n must be an int >= 1"),
        (dict(n=2, m=1, optimizer="sgd"), "optimizer must be"),
        (dict(n=2, m=1, max_points=0), "max_points must be"),
        (dict(n=2, m=1, lr=-1.0), "lr must be positive"),
        (dict(n=2, m=1, prior_mean=torch.zeros(2, 3)), r"prior_mean must have shape \(2, 2\)"),
        (dict(n=2, m=1, prior_mean="zero"), "prior_mean must be None"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MatrixVariateGP(**kwargs)


def test_bad_query_shapes_raise():
    gp = MatrixVariateGP(2, 1)
    for call in (gp.posterior, gp.jet):
        with pytest.raises(ValueError, match=r"x must have shape \(batch, 2\)"):
            call(torch.zeros(3, dtype=DT))
    with pytest.raises(ValueError, match="x2 must have shape"):
        gp.cross_covariance(torch.zeros(1, 2), torch.zeros(1, 3))
    with pytest.raises(ValueError, match=r"u must have shape \(batch, 1\)"):
        gp.predict(torch.zeros(2, 2), torch.zeros(2, 2))


@pytest.mark.parametrize("make", [lambda: MatrixVariateGP(2, 1), lambda: OracleModel(PendulumEnv())])
def test_model_contract(make):
    """Every DynamicsModel: shapes, float64, symmetric B and beta12, predict consistent with posterior."""
    _, X, U, Xdot = random_transitions(30, seed=2)
    model = make()
    assert model.fit(X, U, Xdot) is model
    x = X[:7] + 0.05
    jet = model.jet(x)
    expected = dict(M=(7, 2, 2), B=(7, 2, 2), A=(2, 2), J=(7, 2, 2), g=(7, 2), beta12=(7, 2, 2), G=(7, 2, 2))
    for name, value in jet._asdict().items():
        assert tuple(value.shape) == expected[name], name
        assert value.dtype == DT and torch.isfinite(value).all(), name
    torch.testing.assert_close(jet.B, jet.B.mT)
    torch.testing.assert_close(jet.beta12, jet.beta12.mT)
    assert model.cross_covariance(x[:3], x[:4]).shape == (3, 4, 2, 2)
    mean, cov = model.predict(x, U[:7])
    assert mean.shape == (7, 2) and cov.shape == (7, 2, 2)


# ---------------------------------------------------------------------------------------------- data budget
def seed_and_cluster(n_seed: int = 50, n_new: int = 600, seed: int = 3):
    """Pendulum transitions: seed data in θ ∈ [2.0, 2.6], then many newer ones clustered in θ ∈ [3.4, 4.0]."""
    gen = torch.Generator().manual_seed(seed)
    env = PendulumEnv()

    def box(k: int, theta_low: float) -> torch.Tensor:
        return torch.tensor([theta_low, -1.0], dtype=DT) + torch.tensor([0.6, 2.0], dtype=DT) * torch.rand(
            k, 2, dtype=DT, generator=gen
        )

    X = torch.cat([box(n_seed, 2.0), box(n_new, 3.4)])
    U = 7.5 * (2 * torch.rand(len(X), 1, dtype=DT, generator=gen) - 1)
    Xdot = env.xdot(X, U)
    probe = box(20, 2.0)
    return X, U, Xdot, probe


BUDGET_HYPER = dict(
    lengthscale=[0.4, 1.0],
    A=torch.diag(torch.tensor([1.0, 4.0])),
    Bbar=torch.diag(torch.tensor([1.0, 0.05])),
    noise=1e-4,
)


def drift_std(gp: MatrixVariateGP, x: torch.Tensor) -> torch.Tensor:
    """Posterior std of the drift column, √B_k(x, x)₀₀, (b,)."""
    return gp.posterior(x).B[:, 0, 0].clamp_min(0).sqrt()


def test_variance_selection_keeps_the_seed_region_newest_loses_it():
    X, U, Xdot, probe = seed_and_cluster()
    full = MatrixVariateGP.from_hyperparameters(**BUDGET_HYPER, X=X, U=U, Xdot=Xdot)
    ratios = {}
    for rule in ("newest", "variance"):
        gp = MatrixVariateGP.from_hyperparameters(
            **BUDGET_HYPER, X=X, U=U, Xdot=Xdot, max_points=200, selection=rule
        )
        assert gp.num_points == 200 and gp.num_dropped == len(X) - 200
        assert torch.equal(gp.X_train, X[gp.kept_indices])
        ratios[rule] = float((drift_std(gp, probe) / drift_std(full, probe)).max())
    print(f"\nprobe std / uncapped std (max over the seed region): {ratios}")
    assert ratios["newest"] > 30.0  # the seed region is forgotten: the std there jumps to the prior's
    assert ratios["variance"] < 2.0


def test_variance_selection_matches_a_dense_greedy_reference():
    """Each pick maximises K_ii − K_iS K_SS⁻¹ K_Si, computed here by dense solves."""
    X, U, Xdot, hyper, _ = tiny_problem(2, 1, k=40, seed=4)
    hyper["noise"] = 0.3  # large enough that leaving σ² out of K anywhere changes the picks
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot, max_points=15)
    Ubar = torch.cat([torch.ones(len(X), 1, dtype=DT), U], dim=1)
    K = rbf(X, X, hyper["lengthscale"]) * (Ubar @ hyper["Bbar"] @ Ubar.T) + hyper["noise"] * torch.eye(
        len(X), dtype=DT
    )
    chosen: list[int] = []
    for _ in range(15):
        S = torch.tensor(chosen, dtype=torch.long)
        var = K.diagonal() - (K[:, S] * torch.linalg.solve(K[S][:, S], K[S, :]).T).sum(1)
        var[S] = -math.inf
        chosen.append(int(var.argmax()))
    assert gp.kept_indices.tolist() == sorted(chosen)
    assert gp.kept_indices.tolist() != list(range(25, 40))  # not the newest


def test_selection_is_deterministic_and_respects_the_cap():
    X, U, Xdot, _ = seed_and_cluster(n_seed=30, n_new=200)
    kept = [MatrixVariateGP(2, 1, iterations=3, max_points=60).fit(X, U, Xdot).kept_indices for _ in range(2)]
    assert torch.equal(kept[0], kept[1]) and len(kept[0]) == 60
    assert (kept[0] < 30).sum() >= 10  # the fit keeps seed points too
    for cap in (1, 59, 229):
        gp = MatrixVariateGP.from_hyperparameters(**BUDGET_HYPER, X=X, U=U, Xdot=Xdot, max_points=cap)
        assert gp.num_points == cap and len(set(gp.kept_indices.tolist())) == cap


def test_a_condition_on_appended_rows_selects_among_the_kept_and_the_appended():
    X, U, Xdot, _ = seed_and_cluster(n_seed=30, n_new=200)
    gp = MatrixVariateGP.from_hyperparameters(
        **BUDGET_HYPER, X=X[:150], U=U[:150], Xdot=Xdot[:150], max_points=40
    )
    first = gp.kept_indices
    gp.condition(X, U, Xdot)  # rows 150.. appended
    candidates = torch.cat([first, torch.arange(150, len(X))])
    Ubar = torch.cat([torch.ones(len(candidates), 1, dtype=DT), U[candidates]], dim=1)
    h = {key: torch.as_tensor(value, dtype=DT) for key, value in BUDGET_HYPER.items()}
    expected = candidates[
        greedy_variance_indices(X[candidates], Ubar, h["lengthscale"], h["Bbar"], float(h["noise"]), 40)
    ]
    assert gp.kept_indices.tolist() == expected.tolist() and gp.num_dropped == len(X) - 40
    assert torch.equal(gp.X_train, X[gp.kept_indices])
    full = MatrixVariateGP.from_hyperparameters(**BUDGET_HYPER, X=X, U=U, Xdot=Xdot, max_points=40)
    assert full.kept_indices.tolist() != expected.tolist()  # the restriction is real on this data
    # data that does not extend the last data given (a changed row), and incremental=False, select among all
    changed = X.clone()
    changed[0, 0] += 1e-3
    gp.condition(changed, U, Xdot)
    reference = MatrixVariateGP.from_hyperparameters(**BUDGET_HYPER, X=changed, U=U, Xdot=Xdot, max_points=40)
    assert torch.equal(gp.kept_indices, reference.kept_indices)
    plain = MatrixVariateGP.from_hyperparameters(
        **BUDGET_HYPER, X=X[:150], U=U[:150], Xdot=Xdot[:150], max_points=40, incremental=False
    )
    assert torch.equal(plain.condition(X, U, Xdot).kept_indices, full.kept_indices)


@pytest.mark.parametrize("rule", ["variance", "newest"])
def test_below_the_cap_nothing_changes(rule):
    X, U, Xdot, hyper, Z = tiny_problem(2, 1, k=8)
    for cap in (8, 100):
        capped = MatrixVariateGP.from_hyperparameters(
            **hyper, X=X, U=U, Xdot=Xdot, max_points=cap, selection=rule
        )
        assert capped.num_dropped == 0 and capped.kept_indices.tolist() == list(range(8))
        torch.testing.assert_close(capped.X_train, X, rtol=0, atol=0)
        full = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
        torch.testing.assert_close(capped.posterior(Z).B, full.posterior(Z).B, rtol=0, atol=0)


def test_bad_selection_raises():
    with pytest.raises(ValueError, match=r"selection must be one of \('variance', 'newest'\); got 'oldest'"):
        MatrixVariateGP(2, 1, selection="oldest")


# ------------------------------------------------------------------------------------------ fit failures
def failing_cholesky(monkeypatch, after: int, once: bool):
    """Make the likelihood's Cholesky of K raise after `after` successful calls (once, or from then on)."""
    from safelearn.models import likelihood

    calls = {"K": 0}
    real = likelihood.cholesky

    def patched(K, what, *args, **kwargs):
        if what.startswith("the k×k"):
            calls["K"] += 1
            if calls["K"] == after + 1 or (calls["K"] > after and not once):
                raise torch.linalg.LinAlgError(f"{what} is not positive definite (forced)")
        return real(K, what, *args, **kwargs)

    monkeypatch.setattr(likelihood, "cholesky", patched)


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_training_failure_midway_stops_early_and_is_recorded(monkeypatch, optimizer):
    _, X, U, Xdot = random_transitions(40, seed=5)
    failing_cholesky(monkeypatch, after=4, once=True)
    gp = MatrixVariateGP(2, 1, iterations=30, optimizer=optimizer).fit(X, U, Xdot)
    info = gp.fit_info
    assert info.stopped_early and not info.failed
    assert 1 <= info.iterations < 30
    assert math.isfinite(info.mll_final) and info.mll_final >= info.mll_initial - 1e-12
    assert torch.isfinite(gp.posterior(X[:3]).B).all()
    monkeypatch.undo()
    clean = MatrixVariateGP(2, 1, iterations=30, optimizer=optimizer).fit(X, U, Xdot).fit_info
    assert not clean.stopped_early and not clean.failed


def test_training_failure_at_the_start_raises_and_keeps_the_model(monkeypatch):
    _, X, U, Xdot = random_transitions(40, seed=6)
    gp = MatrixVariateGP(2, 1, iterations=5).fit(X[:20], U[:20], Xdot[:20])
    before = gp.posterior(X[:5])
    state = {key: value.clone() for key, value in gp.hyper.state_dict().items()}
    failing_cholesky(monkeypatch, after=0, once=False)
    with pytest.raises(torch.linalg.LinAlgError, match=r"MatrixVariateGP\.fit failed at the starting"):
        gp.fit(X, U, Xdot)
    assert gp.fit_info.failed and gp.fit_info.stopped_early and math.isnan(gp.fit_info.mll_final)
    assert gp.num_points == 20
    for a, b in zip(gp.posterior(X[:5]), before, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for key, value in gp.hyper.state_dict().items():
        torch.testing.assert_close(value, state[key], rtol=0, atol=0)


def quadrotor_transitions(k: int, seed: int):
    """The planar quadrotor (n = 6, m = 2, F = [f g] 6 × 3): states uniform in a box inside its safe set, both
    thrusts uniform in [−1, 1], ẋ = F(x)ū."""
    env, gen = Quadrotor2DEnv(), torch.Generator().manual_seed(seed)
    low = torch.tensor([0.0, -0.5, 0.15, -0.5, -0.4, -2.0], dtype=DT)
    high = torch.tensor([1.0, 0.5, 1.0, 0.5, 0.4, 2.0], dtype=DT)
    X = low + (high - low) * torch.rand(k, 6, dtype=DT, generator=gen)
    U = 2 * torch.rand(k, 2, dtype=DT, generator=gen) - 1
    return env, X, U, env.xdot(X, U)


@pytest.mark.slow
def test_learns_quadrotor_dynamics_with_two_inputs():
    """m = 2 as test_learns_pendulum_dynamics for m = 1: trained on 60 transitions, the 3-column F is accurate
    (each entry's RMSE < 2% of its size, the torque column ±b within 1%) and calibrated (normalised RMSE,
    95% coverage) on held-out states, and ARD finds that F does not depend on the positions x and z."""
    env, X, U, Xdot = quadrotor_transitions(60, seed=0)
    gp = MatrixVariateGP(6, 2, iterations=60).fit(X, U, Xdot)
    assert gp.fit_info.mll_final > gp.fit_info.mll_initial + 1.0 and not gp.fit_info.failed
    _, grid, _, _ = quadrotor_transitions(300, seed=1)
    grid = 0.9 * grid + 0.1 * grid.mean(0)  # inside the data box
    F_true = env.dynamics(grid)
    post = gp.posterior(grid)
    assert post.M.shape == (300, 6, 3) and post.B.shape == (300, 3, 3)
    err = vec_cols(F_true - post.M)  # (b, 18)
    Sigma = torch.stack([torch.kron(B, post.A) for B in post.B])
    Sigma = Sigma + 1e-10 * Sigma.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] * torch.eye(18, dtype=DT)
    maha = (err[:, None, :] @ torch.linalg.solve(Sigma, err[:, :, None])).squeeze() / 18
    coverage = float((err.abs() <= 1.96 * Sigma.diagonal(dim1=-2, dim2=-1).sqrt()).double().mean())
    size = vec_cols(F_true).abs().mean(0)  # the mean |entry| of F, 0 for the structural zeros
    relative = err.square().mean(0).sqrt()[size > 0] / size[size > 0]
    assert coverage >= 0.9 and float(maha.mean().sqrt()) < 2.0
    assert float(relative.max()) < 0.02, relative
    torque = env.torque_gain * torch.tensor([-1.0, 1.0], dtype=DT)
    torch.testing.assert_close(post.M[:, 5, 1:].mean(0), torque, rtol=0.01, atol=0.0)
    ell = gp.lengthscale
    assert min(ell[0], ell[2]) > 5 * ell[4]  # x and z do not enter F; θ does (sin θ, cos θ)


# ------------------------------------------------------------------------------------- mutation-found gaps
def test_mean_in_chunks_matches_the_dense_reference_for_every_state():
    """`mean` splits the batch into chunks (here one state each); every chunk must be returned."""
    X, U, Xdot, hyper, Z = tiny_problem(3, 2)
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot, chunk_elements=7)
    mean, _, _ = dense_joint(X, U, Xdot, Z, hyper)
    torch.testing.assert_close(vec_cols(gp.mean(Z)), mean, rtol=1e-8, atol=1e-9)


def test_many_states_by_the_blocked_gemm_match_the_dense_reference():
    """More than _SMALL states take the cached GEMM in column blocks of L⁻ᵀ; k = 150 spans three blocks."""
    X, U, Xdot, hyper, _ = tiny_problem(2, 2, k=150, seed=5)
    Z = torch.rand(posterior._SMALL + 4, 2, dtype=DT, generator=torch.Generator().manual_seed(6)) * 2 - 1
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
    mean, cov, _ = dense_joint(X, U, Xdot, Z, hyper)
    post, nc = gp.posterior(Z), 2 * 3
    torch.testing.assert_close(vec_cols(post.M), mean, rtol=1e-8, atol=1e-9)
    for p in range(len(Z)):
        block = cov[p * nc : (p + 1) * nc, p * nc : (p + 1) * nc]
        torch.testing.assert_close(torch.kron(post.B[p], post.A), block, rtol=1e-7, atol=1e-9)
    torch.testing.assert_close(gp.jet(Z).B, post.B, rtol=1e-9, atol=1e-11)


def test_from_hyperparameters_reads_m_from_bbar_not_from_a():
    gp = MatrixVariateGP.from_hyperparameters([1.0, 1.0], torch.eye(2), torch.eye(3), 1e-2)
    assert (gp.n, gp.m) == (2, 2)
    assert gp.posterior(torch.zeros(1, 2, dtype=DT)).M.shape == (1, 2, 3)


OTHER_HYPER = dict(BUDGET_HYPER, lengthscale=[1.0, 0.3], Bbar=torch.diag(torch.tensor([1.0, 0.5])))


def test_new_hyperparameters_make_the_next_selection_among_all_rows():
    """The rows kept under other hyperparameters are no longer the candidates of an incremental condition."""
    X, U, Xdot, _ = seed_and_cluster(n_seed=30, n_new=200)
    gp = MatrixVariateGP.from_hyperparameters(
        **BUDGET_HYPER, X=X[:150], U=U[:150], Xdot=Xdot[:150], max_points=40
    )
    gp.set_hyperparameters(**OTHER_HYPER).condition(X, U, Xdot)
    fresh = MatrixVariateGP.from_hyperparameters(**OTHER_HYPER, X=X, U=U, Xdot=Xdot, max_points=40)
    assert gp.kept_indices.tolist() == fresh.kept_indices.tolist()


def test_one_appended_row_in_a_new_region_is_kept():
    """The first appended row is a candidate: far from every kept row its variance is the largest."""
    X, U, Xdot, _ = seed_and_cluster(n_seed=30, n_new=200)
    gp = MatrixVariateGP.from_hyperparameters(
        **BUDGET_HYPER, X=X[:150], U=U[:150], Xdot=Xdot[:150], max_points=40
    )
    new = torch.tensor([[5.5, 0.0]], dtype=DT)
    gp.condition(torch.cat([X[:150], new]), torch.cat([U[:150], U[:1]]), torch.cat([Xdot[:150], Xdot[:1]]))
    assert 150 in gp.kept_indices.tolist() and gp.num_points == 40


def test_a_condition_on_the_same_data_after_a_fit_keeps_the_fit_rows():
    """No appended rows: the incremental selection is among the kept rows, so the model keeps its data."""
    X, U, Xdot, _ = seed_and_cluster(n_seed=30, n_new=200)
    gp = MatrixVariateGP(2, 1, iterations=3, max_points=60).fit(X, U, Xdot)
    kept, before = gp.kept_indices.clone(), gp.posterior(X[:5])
    gp.condition(X, U, Xdot)
    assert gp.kept_indices.tolist() == kept.tolist()
    torch.testing.assert_close(gp.posterior(X[:5]).M, before.M, rtol=0, atol=0)


def test_the_first_fit_selects_under_data_based_values_so_the_units_of_x_do_not_matter():
    """Data-based starting values (ℓ from the spread of X) make the cold selection invariant to rescaling X;
    the default ℓ = 1 would not be."""
    X, U, Xdot, _ = seed_and_cluster(n_seed=30, n_new=200)
    kept = [
        MatrixVariateGP(2, 1, iterations=0, max_points=40).fit(s * X, U, Xdot).kept_indices.tolist()
        for s in (1.0, 100.0)
    ]
    assert kept[0] == kept[1] and (torch.tensor(kept[0]) < 30).sum() >= 5


def test_a_warm_fit_without_iterations_keeps_the_prior_in_the_units_of_the_new_data():
    """A warm start re-expresses the hyperparameters in the units of the new data, (B̄, A) → (B̄/c, cA): the
    same ℓ and B̄ ⊗ A, with B̄'s scale tied to the new data, Σ_j B̄_jj·mean(ū_j²) = 1 (module docstring).
    The first data have small actions, the grown data large ones, so the two scales differ."""
    X, U, _, _ = seed_and_cluster(n_seed=30, n_new=200)
    U = torch.cat([0.1 * U[:30], U[30:]])
    Xdot = PendulumEnv().xdot(X, U)
    gp = MatrixVariateGP(2, 1, iterations=0).fit(X[:30], U[:30], Xdot[:30])
    before = (gp.lengthscale, torch.kron(gp.Bbar, gp.A))
    gp.fit(X, U, Xdot)
    torch.testing.assert_close(gp.lengthscale, before[0], rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(torch.kron(gp.Bbar, gp.A), before[1], rtol=1e-10, atol=1e-12)
    ubar = torch.cat([torch.ones(len(U), 1, dtype=DT), U], dim=1)
    signal = float((gp.Bbar.diagonal() * ubar.square().mean(0)).sum())
    assert signal == pytest.approx(1.0, rel=1e-10)


def test_a_capped_fit_starts_from_and_reports_on_the_kept_data():
    """B̄'s scale is tied to the kept rows, Σ_j B̄_jj·mean_kept(ū_j²) = 1, and fit_info's log p(Y) is per kept
    datum, log p(Y_kept)/(k_kept·n)."""
    X, U, Xdot, _ = seed_and_cluster(n_seed=30, n_new=200)
    gp = MatrixVariateGP(2, 1, iterations=0, max_points=40).fit(X, U, Xdot)
    ubar = torch.cat([torch.ones(40, 1, dtype=DT), gp.U_train], dim=1)
    assert float((gp.Bbar.diagonal() * ubar.square().mean(0)).sum()) == pytest.approx(1.0, rel=1e-10)
    per_datum = float(gp.log_marginal_likelihood()) / (40 * 2)
    assert gp.fit_info.mll_initial == pytest.approx(per_datum, rel=1e-10)
    assert gp.fit_info.mll_final == pytest.approx(per_datum, rel=1e-10)


def test_a_constant_prior_mean_matches_the_dense_reference():
    """M0 given as an (n, 1+m) tensor (not symmetric, so a transpose would show) is the prior mean everywhere."""
    X, U, Xdot, hyper, Z = tiny_problem(2, 1)
    M0 = torch.tensor([[0.5, -1.0], [2.0, 0.3]], dtype=DT)
    hyper["prior_mean"] = M0
    gp = MatrixVariateGP.from_hyperparameters(**hyper, X=X, U=U, Xdot=Xdot)
    mean, _, _ = dense_joint(X, U, Xdot, Z, dict(hyper, prior_mean=lambda x: M0.expand(len(x), 2, 2)))
    torch.testing.assert_close(vec_cols(gp.posterior(Z).M), mean, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(vec_cols(gp.mean(Z)), mean, rtol=1e-8, atol=1e-9)


def test_the_prior_share_of_one_transition_is_its_closed_form():
    """One transition (x₀, ū₀): K = ū₀ᵀB̄ū₀ + σ², C(x) = κ(x, x₀) ū₀ᵀB̄, so
    tr B_k(x, x) / tr B̄ = 1 − κ(x, x₀)² ‖B̄ū₀‖² / ((ū₀ᵀB̄ū₀ + σ²) tr B̄): near 0 is not reached by one u, and it
    tends to 1 far from x₀."""
    g = torch.Generator().manual_seed(3)
    n, m = 2, 2
    R = torch.randn(1 + m, 1 + m, generator=g, dtype=DT)
    Bbar, ell, noise = R @ R.T + 0.5 * torch.eye(1 + m, dtype=DT), torch.tensor([0.7, 1.3], dtype=DT), 0.05
    x0, u0 = torch.tensor([[0.2, -0.4]], dtype=DT), torch.tensor([[0.5, -1.0]], dtype=DT)
    gp = MatrixVariateGP.from_hyperparameters(
        ell, torch.eye(n, dtype=DT), Bbar, noise, X=x0, U=u0, Xdot=torch.tensor([[0.3, 0.1]], dtype=DT)
    )
    x = torch.cat([x0, x0 + torch.tensor([[0.5, 0.9]], dtype=DT), torch.tensor([[40.0, -40.0]], dtype=DT)])
    ubar = torch.cat([torch.ones(1, dtype=DT), u0[0]])
    kappa = torch.exp(-0.5 * (((x - x0) / ell) ** 2).sum(-1))
    expected = 1 - kappa**2 * (Bbar @ ubar).square().sum() / (
        (ubar @ Bbar @ ubar + noise) * torch.trace(Bbar)
    )
    torch.testing.assert_close(gp.prior_share(x), expected, rtol=1e-10, atol=1e-12)
    assert float(gp.prior_share(x)[-1]) == pytest.approx(1.0, abs=1e-12)
