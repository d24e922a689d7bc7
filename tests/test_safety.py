"""Tests of safelearn.safety: the moments of CBC⁽ʳ⁾ against Monte Carlo, exact references and closed forms.

The reference for CBC⁽²⁾ is its definition: joint posterior samples of vec F at x and x ± ε_d e_d (covariance
B_k(x_i, x_j) ⊗ A from `model.cross_covariance`), p = ∇ₓ(L_f h) by central differences and
CBC⁽²⁾ = pᵀF(x)ū + k1·h + k2·∇hᵀF(x)e0. The same finite-difference CBC is a quadratic form zᵀWz + lᵀz + const
in the jointly Gaussian z = vec F(points), whose mean and variance are also computed exactly (no sampling)
to show that the finite-difference error is negligible.
"""

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch

from safelearn.barriers import AngularSectorBarrier, Barrier, HalfSpaceBarrier
from safelearn.chance import ChanceConstraint
from safelearn.ecbf import true_cbc
from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.envs.quadrotor2d import Quadrotor2DEnv
from safelearn.models.base import Jet, Posterior
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel
from safelearn.moments import form_r2, project_psd
from safelearn.safety import (
    CBCForm,
    Verification,
    cbc_form,
    cbc_forms,
    cbc_moments,
    chance_constraint,
    confidence_factor,
    verify,
)

DT = torch.float64
N_MC = 200_000


# ------------------------------------------------------------------------------------------------ systems


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _uniform(gen: torch.Generator, k: int, low: list[float], high: list[float]) -> torch.Tensor:
    low_t, high_t = torch.tensor(low, dtype=DT), torch.tensor(high, dtype=DT)
    return low_t + (high_t - low_t) * torch.rand(k, len(low), generator=gen, dtype=DT)


SYSTEMS = {
    # name: (env, barrier, state box (low, high), action box)
    "car": (
        MountainCarEnv(),
        HalfSpaceBarrier(normal=(1.0, 0.0), offset=-0.8, k_alpha=(1.0, 2.0)),
        ([-1.1, -0.06], [0.0, 0.06]),
        1.0,
    ),
    "pendulum": (
        PendulumEnv(),
        AngularSectorBarrier(index=0, center=math.pi / 4, half_width=math.pi / 8, k_alpha=(4.0, 4.0)),
        ([0.4, -2.0], [2.4, 2.0]),
        7.5,
    ),
}


def _data(system: str, k: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    env, _, (low, high), u_max = SYSTEMS[system]
    gen = _gen(seed)
    X = _uniform(gen, k, low, high)
    U = _uniform(gen, k, [-u_max], [u_max])
    Xdot = env.xdot(X, U) + 0.01 * env.xdot(X, U).abs().mean(0) * torch.randn(k, 2, generator=gen, dtype=DT)
    return X, U, Xdot


def _model(system: str, kind: str) -> MatrixVariateGP:
    """A trained GP (30 points, 60 Adam steps), an untrained one (set hyperparameters, conditioned on 6 points)
    or the prior (no data) around the true dynamics as a nominal prior mean (so that J = ∂f/∂x ≠ 0)."""
    if kind == "trained":
        return MatrixVariateGP(n=2, m=1, iterations=60).fit(*_data(system, 30, seed=1))
    if system == "car":
        hyper = dict(lengthscale=[0.4, 0.05], A=[[4e-3, 1e-4], [1e-4, 1e-5]], Bbar=[[1.0, 0.3], [0.3, 0.5]])
    else:
        hyper = dict(lengthscale=[0.8, 1.5], A=[[1.0, 0.2], [0.2, 3.0]], Bbar=[[2.0, -0.4], [-0.4, 1.0]])
    if kind == "prior":
        return MatrixVariateGP.from_hyperparameters(
            **hyper, noise=1e-2, prior_mean=SYSTEMS[system][0].dynamics
        )
    X, U, Xdot = _data(system, 6, seed=2)
    return MatrixVariateGP.from_hyperparameters(**hyper, noise=1e-2, X=X, U=U, Xdot=Xdot)


ModelFactory = Callable[[str, str], MatrixVariateGP]


@pytest.fixture(scope="module")
def model_for() -> ModelFactory:
    """model_for(system, kind): the models of `_model`, each built once per test module."""
    cache: dict[tuple[str, str], MatrixVariateGP] = {}

    def get(system: str, kind: str) -> MatrixVariateGP:
        if (system, kind) not in cache:
            cache[system, kind] = _model(system, kind)
        return cache[system, kind]

    return get


def _states(system: str, b: int, seed: int) -> torch.Tensor:
    _, _, (low, high), _ = SYSTEMS[system]
    return _uniform(_gen(seed), b, low, high)


# ------------------------------------------------------------------------------------ references for r = 2


def _fd_points(x0: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """(1+2n, n): x0, x0 + ε_d e_d (d = 1..n), x0 − ε_d e_d."""
    step = torch.diag(eps)
    return torch.cat([x0[None], x0 + step, x0 - step])


def _joint_gaussian(model: MatrixVariateGP, pts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (D,) and covariance (D, D) of z = vec F at all points, D = P(1+m)n, index (point, column, row)."""
    post = model.posterior(pts)
    cross = model.cross_covariance(pts, pts)  # (P, P, 1+m, 1+m)
    P, n, m1 = post.M.shape
    Sigma = torch.einsum("pqjk,il->pjiqkl", cross, post.A).reshape(P * m1 * n, P * m1 * n)
    return post.M.transpose(1, 2).reshape(-1), 0.5 * (Sigma + Sigma.T)


def _eps(model: MatrixVariateGP) -> torch.Tensor:
    """Central-difference steps ε_d = 3e-4·ℓ_d: the truncation error (~ε²) and the rounding error amplified by
    1/ε² (a trained posterior variance is ~1e-4 of the prior, so B_k carries cancellation) are both ~1e-5."""
    return 3e-4 * model.lengthscale


def mc_cbc2(
    model: MatrixVariateGP, barrier: Barrier, x0: torch.Tensor, ubars: torch.Tensor, n_samples: int, seed: int
) -> torch.Tensor:
    """(n_samples, a) samples of CBC⁽²⁾(x0, u) by its definition, for a actions ubars (a, 1+m)."""
    n, m1 = model.n, model.m + 1
    eps = _eps(model)
    pts = _fd_points(x0, eps)
    mu, Sigma = _joint_gaussian(model, pts)
    # Factor of the correlation matrix by eigh with the rounding-level negative eigenvalues (~1e-12 where the
    # posterior variance is 1e-4 of the prior) clamped at 0; a Cholesky would need a jitter that the central
    # differences amplify by 1/ε.
    scale = Sigma.diagonal().clamp_min(1e-300).sqrt()
    lam, vec = torch.linalg.eigh(Sigma / (scale[:, None] * scale[None, :]))
    L = scale[:, None] * vec * lam.clamp_min(0.0).sqrt()
    z = torch.randn(n_samples, len(mu), generator=_gen(seed), dtype=DT)
    F = (mu + z @ L.T).reshape(n_samples, len(pts), m1, n).transpose(-1, -2)  # (N, P, n, 1+m)
    a, h = barrier.grad(pts), barrier.h(pts)
    lfh = (a * F[..., 0]).sum(-1)  # (N, P)   L_f h = ∇hᵀ f at every point
    p = (lfh[:, 1 : 1 + n] - lfh[:, 1 + n :]) / (2 * eps)  # (N, n)   ∇ₓ(L_f h), central differences
    q = F[:, 0] @ ubars.T  # (N, n, a)   F(x0) ū
    k1, k2 = barrier.k_alpha
    return torch.einsum("nd,nda->na", p, q) + k1 * h[0] + k2 * lfh[:, :1]


def fd_exact_moments(
    model: MatrixVariateGP, barrier: Barrier, x0: torch.Tensor, ubar: torch.Tensor
) -> tuple[float, float]:
    """Exact mean and variance of the finite-difference CBC⁽²⁾ = zᵀWz + lᵀz + const, z ~ N(μ, Σ)."""
    n, m1 = model.n, model.m + 1
    eps = _eps(model)
    pts = _fd_points(x0, eps)
    mu, Sigma = _joint_gaussian(model, pts)
    D = len(mu)

    def idx(point: int, col: int, row: int) -> int:
        return (point * m1 + col) * n + row

    a, h = barrier.grad(pts), barrier.h(pts)
    k1, k2 = barrier.k_alpha
    Tp = torch.zeros(n, D, dtype=DT)  # p = Tp z
    Sq = torch.zeros(n, D, dtype=DT)  # q = Sq z
    lin = torch.zeros(D, dtype=DT)
    for d in range(n):
        for i in range(n):
            Tp[d, idx(1 + d, 0, i)] += a[1 + d, i] / (2 * eps[d])
            Tp[d, idx(1 + n + d, 0, i)] -= a[1 + n + d, i] / (2 * eps[d])
    for i in range(n):
        lin[idx(0, 0, i)] = k2 * a[0, i]
        for j in range(m1):
            Sq[i, idx(0, j, i)] = ubar[j]
    W = 0.5 * (Tp.T @ Sq + Sq.T @ Tp)
    WS = W @ Sigma
    mean = mu @ W @ mu + torch.trace(WS) + lin @ mu + k1 * h[0]
    var = (
        2 * torch.trace(WS @ WS) + 4 * mu @ W @ Sigma @ W @ mu + lin @ Sigma @ lin + 4 * lin @ Sigma @ W @ mu
    )
    return float(mean), float(var)


def design_scalar_moments(
    model: MatrixVariateGP, barrier: Barrier, x: torch.Tensor, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """DESIGN §2.3 scalar formulas for a given ū, one state at a time (independent of the (c, Q) form)."""
    jet = model.jet(x)
    k1, k2 = barrier.k_alpha
    means, variances = [], []
    for i in range(x.shape[0]):
        a, H, h = barrier.grad(x[i : i + 1])[0], barrier.hess(x[i : i + 1])[0], barrier.h(x[i : i + 1])[0]
        M, B, A, J, g, b12, G = jet.M[i], jet.B[i], jet.A, jet.J[i], jet.g[i], jet.beta12[i], jet.G[i]
        ub = torch.cat([torch.ones(1, dtype=DT), u[i]])
        beta, b0 = B[0, 0], B[:, 0]
        e0 = torch.zeros_like(ub)
        e0[0] = 1.0
        mu_p = H @ M @ e0 + J.T @ a
        Sigma_p = beta * H @ A @ H + torch.outer(H @ A @ a, g) + torch.outer(g, H @ A @ a) + (a @ A @ a) * b12
        mu_q = M @ ub
        Sigma_q = (ub @ B @ ub) * A
        Sigma_pq = (b0 @ ub) * H @ A + torch.outer(G @ ub, A @ a)
        cov_p_l = beta * H @ A @ a + (a @ A @ a) * g
        cov_q_l = (ub @ b0) * A @ a
        var_l = (a @ A @ a) * beta
        e_pq = mu_p @ mu_q + torch.trace(Sigma_pq)
        var_pq = (
            mu_p @ Sigma_q @ mu_p
            + mu_q @ Sigma_p @ mu_q
            + 2 * mu_q @ Sigma_pq @ mu_p
            + torch.trace(Sigma_p @ Sigma_q)
            + torch.trace(Sigma_pq @ Sigma_pq)
        )
        means.append(e_pq + k1 * h + k2 * a @ M @ e0)
        variances.append(var_pq + k2**2 * var_l + 2 * k2 * (mu_q @ cov_p_l + mu_p @ cov_q_l))
    return torch.stack(means), torch.stack(variances)


# ------------------------------------------------------------------------------------ Monte Carlo, r = 2


@pytest.mark.parametrize("kind", ["trained", "untrained", "prior"])
@pytest.mark.parametrize("system", ["car", "pendulum"])
def test_cbc2_moments_match_monte_carlo(system: str, kind: str, model_for: ModelFactory) -> None:
    model, (_, barrier, _, u_max) = model_for(system, kind), SYSTEMS[system]
    x = _states(system, 6, seed=10)
    u = torch.tensor([[-0.6 * u_max], [0.9 * u_max]], dtype=DT)
    ubars = torch.cat([torch.ones(2, 1, dtype=DT), u], 1)
    kappa = confidence_factor(0.9)
    for i in range(x.shape[0]):
        mean, var = cbc_moments(model, barrier, x[i], u)  # one state broadcast against two actions
        samples = mc_cbc2(model, barrier, x[i], ubars, N_MC, seed=100 + i)  # (N, 2)
        se = samples.std(0) / math.sqrt(N_MC)
        assert ((samples.mean(0) - mean).abs() / se).max() < 4.0, (i, samples.mean(0), mean, se)
        assert ((samples.var(0) / var - 1).abs()).max() < 0.03, (i, samples.var(0), var)
        for j in range(2):
            fd_mean, fd_var = fd_exact_moments(model, barrier, x[i], ubars[j])
            assert abs(fd_mean - float(mean[j])) < 1e-4 * math.sqrt(var[j])  # the FD error is negligible
            assert fd_var == pytest.approx(float(var[j]), rel=1e-4)
        # Cantelli at the boundary c⁽²⁾ = 0 (ζ = E − κσ): P(CBC⁽²⁾ <= ζ) <= 1 − p, here for p = 0.9.
        zeta_edge = mean - kappa * var.sqrt()
        assert ((samples <= zeta_edge).double().mean(0) <= 0.1).all()


def test_monte_carlo_reference_detects_a_wrong_variance(model_for: ModelFactory) -> None:
    """The MC comparison can fail: dropping the fourth-order term tr(Σ_pqΣ_pq) is detected."""
    model, (_, barrier, _, _) = model_for("pendulum", "untrained"), SYSTEMS["pendulum"]
    x0 = _states("pendulum", 1, seed=11)[0]
    ubar = torch.tensor([[1.0, 2.0]], dtype=DT)
    _, var = cbc_moments(model, barrier, x0, ubar[:, 1:])
    jet = model.jet(x0[None])
    a, H = barrier.grad(x0[None])[0], barrier.hess(x0[None])[0]
    Spq = (jet.B[0][:, 0] @ ubar[0]) * H @ jet.A + torch.outer(jet.G[0] @ ubar[0], jet.A @ a)
    samples = mc_cbc2(model, barrier, x0, ubar, N_MC, seed=5)[:, 0]
    wrong = var - torch.trace(Spq @ Spq) + 2 * torch.trace(Spq) ** 2  # the reference code's substitute
    assert abs(float(samples.var() / var) - 1) < 0.03
    assert abs(float(samples.var() / wrong) - 1) > 0.03


# ------------------------------------------------------------------------------------ exact identities


@pytest.mark.parametrize("system", ["car", "pendulum"])
def test_form_equals_design_scalar_formulas(system: str, model_for: ModelFactory) -> None:
    model, (_, barrier, _, u_max) = model_for(system, "trained"), SYSTEMS[system]
    x = _states(system, 8, seed=20)
    for u0 in (-u_max, 0.3 * u_max, u_max):
        u = torch.full((8, 1), u0, dtype=DT) + torch.linspace(-0.1, 0.1, 8, dtype=DT)[:, None]
        mean, var = cbc_moments(model, barrier, x, u)
        ref_mean, ref_var = design_scalar_moments(model, barrier, x, u)
        torch.testing.assert_close(mean, ref_mean, rtol=1e-10, atol=1e-12 * float(ref_mean.abs().max()))
        torch.testing.assert_close(var, ref_var, rtol=1e-9, atol=1e-12 * float(ref_var.max()))


@pytest.mark.parametrize("system", ["car", "pendulum"])
def test_mean_affine_variance_quadratic_q_psd(system: str, model_for: ModelFactory) -> None:
    model, (_, barrier, _, u_max) = model_for(system, "untrained"), SYSTEMS[system]
    x = _states(system, 16, seed=30)
    us = [torch.full((16, 1), s * u_max, dtype=DT) for s in (-1.0, -0.2, 0.5, 1.0)]
    moments = [design_scalar_moments(model, barrier, x, u) for u in us]
    lam = (us[3] - us[0]) / (us[1] - us[0])  # u3 = u0 + λ(u1 − u0)
    mean0, mean1, mean3 = moments[0][0], moments[1][0], moments[3][0]
    torch.testing.assert_close(mean3, mean0 + lam[:, 0] * (mean1 - mean0), rtol=1e-9, atol=1e-12)
    # var(u) is a quadratic in u (m = 1): the Lagrange interpolant through u0, u1, u2 predicts u3.
    t = [float(u[0, 0]) for u in us]
    basis = [math.prod((t[3] - t[j]) / (t[i] - t[j]) for j in range(3) if j != i) for i in range(3)]
    var_pred = sum(w * moments[i][1] for i, w in enumerate(basis))
    torch.testing.assert_close(moments[3][1], var_pred, rtol=1e-8, atol=1e-12 * float(var_pred.max()))
    form = cbc_form(model, barrier, x)
    assert form.ok.all()
    # Q is PSD before the projection (which would hide a wrong sign): Cov(w) computed by Isserlis.
    _, raw_Q, _ = form_r2(model.jet(x), barrier.h(x), barrier.grad(x), barrier.hess(x), barrier.k_alpha)
    eig = torch.linalg.eigvalsh(raw_Q)
    assert (eig >= -1e-12 * eig.abs().max(-1, keepdim=True).values).all()
    torch.testing.assert_close(form.Q, raw_Q)  # so the projection changed nothing
    torch.testing.assert_close(form.Q, form.L @ form.L.mT)
    for u, (mean, var) in zip(us, moments, strict=True):
        ubar = torch.cat([torch.ones_like(u), u], 1)
        torch.testing.assert_close((form.c * ubar).sum(-1), mean)
        torch.testing.assert_close(torch.einsum("bi,bij,bj->b", ubar, form.Q, ubar), var)


@pytest.mark.parametrize("system", ["car", "pendulum"])
def test_oracle_gives_true_cbc_and_zero_variance(system: str) -> None:
    env, barrier, _, u_max = SYSTEMS[system]
    oracle = OracleModel(env)
    x = _states(system, 32, seed=40)
    u = _uniform(_gen(41), 32, [-u_max], [u_max])
    mean, var = cbc_moments(oracle, barrier, x, u)
    exact = true_cbc(barrier, env.drift, env.gain, x, u)
    torch.testing.assert_close(mean, exact, rtol=1e-10, atol=1e-14)
    assert (var.abs() <= 1e-20).all()
    zeta = float(exact.median().abs())
    res = verify(oracle, barrier, x, u, p=0.99, zeta=zeta)
    assert torch.equal(res.admit, exact > zeta) and res.n_failed == 0


# ------------------------------------------------------------------------------------------- r = 1


def _r1_barrier() -> HalfSpaceBarrier:
    """Pendulum velocity limit ω >= −1.5: relative degree 1 (L_g h = 1/(m l²) != 0)."""
    return HalfSpaceBarrier(normal=(0.0, 1.0), offset=-1.5, k_alpha=(2.0,), relative_degree=1)


def test_r1_closed_form_and_monte_carlo(model_for: ModelFactory) -> None:
    model, barrier = model_for("pendulum", "trained"), _r1_barrier()
    x = _states("pendulum", 6, seed=50)
    u = torch.tensor([[-3.0], [5.0]], dtype=DT)
    post = model.posterior(x)
    a = barrier.grad(x)
    for j in range(2):
        uj = u[j].expand(6, 1)
        ubar = torch.cat([torch.ones(6, 1, dtype=DT), uj], 1)
        mean, var = cbc_moments(model, barrier, x, uj)
        exp_mean = torch.einsum("bi,bij,bj->b", a, post.M, ubar) + 2.0 * barrier.h(x)
        exp_var = torch.einsum("bi,bij,bj->b", ubar, post.B, ubar) * (a @ post.A * a).sum(-1)
        torch.testing.assert_close(mean, exp_mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(var, exp_var, rtol=1e-12, atol=1e-14)
        for i in range(6):  # MC: vec F(x) ~ N(vec M, B ⊗ A), CBC⁽¹⁾ = ∇hᵀFū + k1 h
            Sigma = torch.kron(post.B[i], post.A)
            Lc = torch.linalg.cholesky(Sigma + 1e-14 * Sigma.diagonal().max() * torch.eye(4, dtype=DT))
            z = torch.randn(N_MC, 4, generator=_gen(60 + i), dtype=DT)
            F = (post.M[i].T.reshape(-1) + z @ Lc.T).reshape(N_MC, 2, 2).transpose(-1, -2)
            samples = torch.einsum("i,nij,j->n", a[i], F, ubar[i]) + 2.0 * barrier.h(x[i : i + 1])
            se = samples.std() / math.sqrt(N_MC)
            assert abs(float(samples.mean() - mean[i])) < 4 * se
            assert abs(float(samples.var() / var[i]) - 1) < 0.03


def test_r1_gaussian_factor_is_calibrated(model_for: ModelFactory) -> None:
    """r = 1, Gaussian factor: over GP samples, P(CBC <= ζ | admitted) <= 1 − p, tight at the boundary."""
    model, barrier = model_for("pendulum", "untrained"), _r1_barrier()
    p, zeta, n_states, n_samples = 0.8, 0.1, 200, 2000
    x = _states("pendulum", n_states, seed=70).repeat_interleave(5, 0)
    u = torch.linspace(-7.5, 7.5, 5, dtype=DT).repeat(n_states)[:, None]
    ubar = torch.cat([torch.ones_like(u), u], 1)
    post = model.posterior(x)
    Sigma = torch.einsum("bjk,il->bjikl", post.B, post.A).reshape(-1, 4, 4)  # Cov(vec F) = B ⊗ A
    Lc = torch.linalg.cholesky(Sigma + 1e-12 * torch.eye(4, dtype=DT))
    z = torch.randn(len(x), n_samples, 4, generator=_gen(71), dtype=DT)
    F = (
        (post.M.transpose(1, 2).reshape(-1, 1, 4) + z @ Lc.mT)
        .reshape(len(x), n_samples, 2, 2)
        .transpose(-1, -2)
    )
    cbc = torch.einsum("bi,bsij,bj->bs", barrier.grad(x), F, ubar) + 2.0 * barrier.h(x)[:, None]  # (b, S)
    res = verify(model, barrier, x, u, p=p, zeta=zeta, bound="gaussian")
    assert 50 < int(res.admit.sum()) < len(x) - 50
    violation = (cbc[res.admit] <= zeta).double().mean()
    assert violation <= 1 - p
    # Tight at the boundary: with ζ_i = E_i − Φ⁻¹(p)σ_i every pair violates with probability exactly 1 − p.
    edge = res.mean - confidence_factor(p, "gaussian") * res.var.sqrt()
    rate = (cbc <= edge[:, None]).double().mean()
    assert abs(float(rate) - (1 - p)) < 4 * math.sqrt(p * (1 - p) / cbc.numel())
    cantelli = verify(model, barrier, x, u, p=p, zeta=zeta)
    assert (cbc[cantelli.admit] <= zeta).double().mean() < violation


# ------------------------------------------------------------------------------------- fail safe


class _NaNJet:
    """Wraps a model so that the jet and posterior of the state rows in `bad` contain a NaN."""

    def __init__(self, model: MatrixVariateGP, bad: list[int]) -> None:
        self.model, self.bad, self.n, self.m = model, bad, model.n, model.m

    def jet(self, x: torch.Tensor) -> Jet:
        jet = self.model.jet(x)
        G = jet.G.clone()
        G[self.bad, 0, 1] = float("nan")
        return jet._replace(G=G)

    def posterior(self, x: torch.Tensor) -> Posterior:
        post = self.model.posterior(x)
        B = post.B.clone()
        B[self.bad, 1, 1] = float("inf")
        return post._replace(B=B)


def test_non_finite_input_or_model_is_rejected_and_counted(model_for: ModelFactory) -> None:
    model, (_, barrier, _, _) = model_for("car", "trained"), SYSTEMS["car"]
    x = _states("car", 5, seed=80)
    u = torch.zeros(5, 1, dtype=DT)
    x[1, 0] = float("nan")
    u[3, 0] = float("inf")
    res = verify(model, barrier, x, u, p=0.9, zeta=0.0)
    assert isinstance(res, Verification) and res.n_failed == 2
    assert not res.admit[[1, 3]].any() and torch.isinf(res.c[[1, 3]]).all() and (res.c[[1, 3]] > 0).all()
    assert torch.isfinite(res.c[[0, 2, 4]]).all()
    assert torch.isnan(res.mean[[1, 3]]).all() and torch.isnan(res.var[[1, 3]]).all()
    for r, bar in ((2, barrier), (1, HalfSpaceBarrier((0.0, 1.0), -0.05, (1.0,), relative_degree=1))):
        res = verify(
            _NaNJet(model, [0, 4]), bar, _states("car", 5, seed=81), torch.zeros(5, 1, dtype=DT), 0.9, 0.0
        )
        assert res.n_failed == 2 and not res.admit[[0, 4]].any() and torch.isinf(res.c[[0, 4]]).all(), r
        assert torch.isfinite(res.c[1:4]).all()


def test_failed_factorisation_is_rejected(monkeypatch: pytest.MonkeyPatch, model_for: ModelFactory) -> None:
    model, (_, barrier, _, _) = model_for("pendulum", "trained"), SYSTEMS["pendulum"]
    x, u = _states("pendulum", 4, seed=90), torch.zeros(4, 1, dtype=DT)
    assert verify(model, barrier, x, u, 0.9, 0.0).n_failed == 0
    eigh = np.linalg.eigh  # the form's eigendecomposition (safelearn.moments.project_psd)

    def raising(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise np.linalg.LinAlgError("eigh failed to converge")

    def nan_row(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lam, vec = eigh(Q)
        lam = lam.copy()
        lam[..., 2:, 0] = float("nan")  # rows 2.. of a batch; a single (unbatched) call has no rows 2..
        return lam, vec

    monkeypatch.setattr(np.linalg, "eigh", raising)
    res = verify(model, barrier, x, u, 0.9, 0.0)
    assert res.n_failed == 4 and not res.admit.any() and torch.isinf(res.c).all()
    monkeypatch.setattr(np.linalg, "eigh", nan_row)
    res = verify(model, barrier, x, u, 0.9, 0.0)
    assert res.n_failed == 2 and not res.admit[2:].any() and torch.isfinite(res.c[:2]).all()


# --------------------------------------------------------------------------------- factors and (3.7)


def test_confidence_factors() -> None:
    assert confidence_factor(0.95) == pytest.approx(math.sqrt(19.0))
    assert confidence_factor(0.5, "cantelli") == pytest.approx(1.0)
    assert confidence_factor(0.95, "gaussian") == pytest.approx(1.6448536269514722)
    for p in (0.5001, 0.6, 0.9, 0.999):
        assert confidence_factor(p, "cantelli") > confidence_factor(p, "gaussian") > 0.0


@pytest.mark.parametrize("p", [0.5, 0.3, 0.01])
def test_the_gaussian_factor_refuses_p_at_or_below_one_half(p: float) -> None:
    # Φ⁻¹(p) <= 0 would turn more uncertainty into more admission: the factor itself refuses it.
    with pytest.raises(ValueError, match=r"p=.* bound='gaussian'.*p > 0.5"):
        confidence_factor(p, "gaussian")
    assert confidence_factor(p, "cantelli") > 0.0


def test_chance_constraint_and_verify_agree_with_37(model_for: ModelFactory) -> None:
    model, (_, barrier, _, u_max) = model_for("pendulum", "trained"), SYSTEMS["pendulum"]
    x = _states("pendulum", 64, seed=100)
    u = _uniform(_gen(101), 64, [-u_max], [u_max])
    form = cbc_form(model, barrier, x)
    assert isinstance(form, CBCForm)
    mean, var = cbc_moments(model, barrier, x, u)
    for bound in ("cantelli", "gaussian"):
        kappa = confidence_factor(0.95, bound)
        expected = kappa * var.sqrt() + 0.2 - mean  # (3.7)
        c = chance_constraint(form, u, 0.95, 0.2, bound)
        torch.testing.assert_close(c, expected)
        res = verify(model, barrier, x, u, 0.95, 0.2, bound)
        torch.testing.assert_close(res.c, expected)
        assert torch.equal(res.admit, expected < 0)
        torch.testing.assert_close(res.mean, mean)
        torch.testing.assert_close(res.var, var)
    # Cantelli admits a subset of what the Gaussian factor admits.
    cant, gaus = verify(model, barrier, x, u, 0.95, 0.2), verify(model, barrier, x, u, 0.95, 0.2, "gaussian")
    assert not (cant.admit & ~gaus.admit).any() and int(gaus.admit.sum()) > int(cant.admit.sum())


def test_the_forms_of_a_set_are_each_barriers_form_whichever_relative_degree_comes_first(
    model_for: ModelFactory,
) -> None:
    """A set whose first barrier has relative degree 1 and a later one 2 (a velocity limit before the track end)
    still gets the model's jet, and each barrier's form is its own `cbc_form`."""
    model, (_, barrier, _, _) = model_for("car", "untrained"), SYSTEMS["car"]
    velocity = HalfSpaceBarrier((0.0, 1.0), -0.05, k_alpha=(2.0,), relative_degree=1)
    x = _states("car", 5, seed=112)
    forms = cbc_forms(model, [velocity, barrier], x)
    for j, alone in enumerate((velocity, barrier)):
        form = cbc_form(model, alone, x)
        torch.testing.assert_close(forms.barrier(j).c, form.c, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(forms.barrier(j).Q, form.Q, rtol=1e-10, atol=1e-14)


def test_the_projection_clamps_negative_eigenvalues_to_the_nearest_psd_matrix() -> None:
    """Q = R diag(2, −1) Rᵀ projects onto R diag(2, 0) Rᵀ, the nearest PSD matrix in the Frobenius norm (a
    negative eigenvalue is dropped, not flipped: a flipped one would add variance the belief does not have)."""
    angle = 0.3
    R = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=DT)
    Q = (R @ torch.diag(torch.tensor([2.0, -1.0], dtype=DT)) @ R.T)[None]
    c = torch.tensor([[0.5, -0.25]], dtype=DT)
    c_out, L, ok = project_psd(c, Q, torch.ones(1, dtype=torch.bool))
    expected = R @ torch.diag(torch.tensor([2.0, 0.0], dtype=DT)) @ R.T
    assert bool(ok[0]) and torch.equal(c_out, c)
    torch.testing.assert_close((L @ L.mT)[0], expected, rtol=0, atol=1e-14)


def test_single_state_broadcast_against_many_actions(model_for: ModelFactory) -> None:
    model, (_, barrier, _, _) = model_for("car", "untrained"), SYSTEMS["car"]
    x0 = _states("car", 1, seed=110)
    u = torch.linspace(-1, 1, 7, dtype=DT)[:, None]
    single = verify(model, barrier, x0[0], u, 0.9, 0.05)
    many = verify(model, barrier, x0.expand(7, 2), u, 0.9, 0.05)
    assert single.admit.shape == (7,)
    torch.testing.assert_close(single.c, many.c)
    torch.testing.assert_close(chance_constraint(cbc_form(model, barrier, x0), u, 0.9, 0.05), many.c)
    one_u = verify(model, barrier, x0.expand(7, 2), u[2], 0.9, 0.05)
    torch.testing.assert_close(one_u.c, many.c[2].expand(7))
    mean, var = cbc_moments(model, barrier, x0, u)
    torch.testing.assert_close((mean, var), (many.mean, many.var))
    xs = _states("car", 7, seed=111)
    mean, var = cbc_moments(model, barrier, xs, u[2])
    torch.testing.assert_close((mean, var), cbc_moments(model, barrier, xs, u[2].expand(7, 1)))


# ----------------------------------------------------------------------------------------- bad input


def test_bad_input_raises_clear_errors(model_for: ModelFactory) -> None:
    model, (_, barrier, _, _) = model_for("car", "untrained"), SYSTEMS["car"]
    x, u = _states("car", 3, seed=120), torch.zeros(3, 1, dtype=DT)
    for p in (0.0, 1.0, -0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="p must be"):
            verify(model, barrier, x, u, p, 0.1)
    for zeta in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="zeta must be"):
            verify(model, barrier, x, u, 0.9, zeta)
    with pytest.raises(ValueError, match="bound must be one of"):
        confidence_factor(0.9, "chebyshev")
    with pytest.raises(ValueError, match=r"x must have shape \(batch, n=2\)"):
        verify(model, barrier, torch.zeros(3, 3, dtype=DT), u, 0.9, 0.1)
    with pytest.raises(ValueError, match=r"u must have shape \(batch, m=1\)"):
        verify(model, barrier, x, torch.zeros(3, 2, dtype=DT), 0.9, 0.1)
    with pytest.raises(ValueError, match=r"u must have shape"):
        cbc_moments(model, barrier, x, torch.zeros(3, dtype=DT))
    with pytest.raises(ValueError, match="same batch size"):
        verify(model, barrier, x, torch.zeros(2, 1, dtype=DT), 0.9, 0.1)
    with pytest.raises(ValueError, match="form batch 3 and u batch 2"):
        chance_constraint(cbc_form(model, barrier, x), torch.zeros(2, 1, dtype=DT), 0.9, 0.1)
    r3 = HalfSpaceBarrier((1.0, 0.0), -0.8, k_alpha=(1.0, 3.0, 3.0), relative_degree=3)
    with pytest.raises(NotImplementedError, match="relative_degree=3"):
        cbc_form(model, r3, x)


# ------------------------------------------------------------------------ two inputs: the quadrotor, m = 2

QUAD = Quadrotor2DEnv()
QUAD_BOX = ([0.0, -0.5, 0.15, -0.5, -0.4, -2.0], [1.0, 0.5, 1.0, 0.5, 0.4, 2.0])  # inside the safe set
QUAD_HYPER = (
    dict(  # the scales of the quadrotor's F: ~1 m/s per kinematic row, ~10 m/s² and ~300 rad/s² below
        lengthscale=[1.5, 1.0, 1.5, 1.0, 0.4, 2.0],
        A=torch.diag(torch.tensor([0.3, 4.0, 0.3, 4.0, 1.0, 900.0], dtype=DT)) + 0.05,
        Bbar=[[1.0, 0.2, -0.1], [0.2, 0.6, 0.25], [-0.1, 0.25, 0.6]],
        noise=1e-2,
    )
)


def _quad_data(k: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """k transitions of the quadrotor: states uniform in QUAD_BOX, both thrusts uniform in [−1, 1], ẋ = F(x)ū."""
    gen = _gen(seed)
    X = _uniform(gen, k, *QUAD_BOX)
    U = _uniform(gen, k, [-1.0, -1.0], [1.0, 1.0])
    return X, U, QUAD.xdot(X, U)


@pytest.fixture(scope="module")
def quad_model() -> Callable[[str], MatrixVariateGP]:
    """quad_model(kind): a GP with a 3-column F trained on 40 transitions, one with set hyperparameters
    conditioned on 8, or the prior around the true F (so that J = ∂f/∂x ≠ 0); each built once per module."""
    cache: dict[str, MatrixVariateGP] = {}

    def get(kind: str) -> MatrixVariateGP:
        if kind not in cache:
            if kind == "trained":
                cache[kind] = MatrixVariateGP(n=6, m=2, iterations=40).fit(*_quad_data(40, seed=1))
            elif kind == "prior":
                cache[kind] = MatrixVariateGP.from_hyperparameters(**QUAD_HYPER, prior_mean=QUAD.dynamics)
            else:
                X, U, Xdot = _quad_data(8, seed=2)
                cache[kind] = MatrixVariateGP.from_hyperparameters(**QUAD_HYPER, X=X, U=U, Xdot=Xdot)
        return cache[kind]

    return get


def _mc_chunks(model, barrier, x0, ubars, chunks: int, seed: int) -> torch.Tensor:
    """`mc_cbc2` in chunks of 25 000 draws (z = vec F at 13 points has 234 entries): (25 000·chunks, a)."""
    return torch.cat([mc_cbc2(model, barrier, x0, ubars, 25_000, seed + i) for i in range(chunks)])


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["trained", "untrained", "prior"])
def test_cbc2_moments_match_monte_carlo_for_two_inputs(kind: str, quad_model) -> None:
    """m = 2 as test_cbc2_moments_match_monte_carlo for m = 1: the floor (authority through cos θ·thrust) and a
    tilt barrier (through the torque) of the quadrotor, ū ∈ R³, against draws of the joint posterior of F."""
    model = quad_model(kind)
    x = _uniform(_gen(12), 2, *QUAD_BOX)  # one state for each barrier
    u = torch.tensor([[0.3, 0.35], [-0.6, 0.9]], dtype=DT)  # about hover, and a turn
    ubars = torch.cat([torch.ones(2, 1, dtype=DT), u], 1)
    kappa = confidence_factor(0.9)
    for i, barrier in enumerate((QUAD.barriers["floor"], QUAD.barriers["tilt_right"])):
        mean, var = cbc_moments(model, barrier, x[i], u)
        samples = _mc_chunks(model, barrier, x[i], ubars, chunks=4, seed=200 + 10 * i)  # (100 000, 2)
        se = samples.std(0) / math.sqrt(samples.shape[0])
        assert ((samples.mean(0) - mean).abs() / se).max() < 4.0, (kind, i, samples.mean(0), mean, se)
        assert ((samples.var(0) / var - 1).abs()).max() < 0.03, (kind, i, samples.var(0), var)
        for j in range(2):
            fd_mean, fd_var = fd_exact_moments(model, barrier, x[i], ubars[j])
            assert abs(fd_mean - float(mean[j])) < 1e-4 * math.sqrt(var[j])  # the FD error is negligible
            assert fd_var == pytest.approx(float(var[j]), rel=1e-4)
        edge = mean - kappa * var.sqrt()  # Cantelli at c⁽²⁾ = 0: P(CBC⁽²⁾ <= ζ) <= 1 − p
        assert ((samples <= edge).double().mean(0) <= 0.1).all()


def test_two_input_form_equals_the_design_formulas_mean_affine_variance_quadratic(quad_model) -> None:
    """E = cᵀū and Var = ūᵀQū for u ∈ R² equal DESIGN §2.3's scalar formulas, for both kinds of barrier; Q is
    PSD before the projection; the set form holds each barrier's form; the oracle gives the true CBC, Var 0."""
    model = quad_model("untrained")
    x = _uniform(_gen(31), 8, *QUAD_BOX)
    us = [_uniform(_gen(32 + j), 8, [-1.0, -1.0], [1.0, 1.0]) for j in range(4)]
    for barrier in QUAD.barriers:
        form = cbc_form(model, barrier, x)
        assert form.ok.all() and form.c.shape == (8, 3) and form.Q.shape == (8, 3, 3)
        _, raw_Q, _ = form_r2(model.jet(x), barrier.h(x), barrier.grad(x), barrier.hess(x), barrier.k_alpha)
        eig = torch.linalg.eigvalsh(raw_Q)
        assert (eig >= -1e-12 * eig.abs().max(-1, keepdim=True).values).all()
        for u in us:
            ubar = torch.cat([torch.ones(8, 1, dtype=DT), u], 1)
            mean, var = design_scalar_moments(model, barrier, x, u)
            torch.testing.assert_close((form.c * ubar).sum(-1), mean, rtol=1e-10, atol=1e-10)
            quad = torch.einsum("bi,bij,bj->b", ubar, form.Q, ubar)
            torch.testing.assert_close(quad, var, rtol=1e-9, atol=1e-12 * float(var.max()))
    forms = cbc_forms(model, QUAD.barriers, x)
    assert forms.c.shape == (8, 3, 3) and forms.L.shape == (8, 3, 3, 3)
    for j, barrier in enumerate(QUAD.barriers):
        torch.testing.assert_close(forms.barrier(j).c, cbc_form(model, barrier, x).c)
    oracle, u = OracleModel(QUAD), us[0]
    for barrier in QUAD.barriers:
        mean, var = cbc_moments(oracle, barrier, x, u)
        torch.testing.assert_close(
            mean, true_cbc(barrier, QUAD.drift, QUAD.gain, x, u), rtol=1e-10, atol=1e-10
        )
        assert (var.abs() <= 1e-20 * (1 + mean.abs())).all()


def test_the_joint_chance_constraint_of_three_barriers_for_two_inputs(quad_model) -> None:
    """ChanceConstraint on the quadrotor's set: c = max_j c_j with κ at p_J = 1 − (1 − p)/3, each c_j the single
    barrier's (3.7), u ∈ R² broadcast against one state."""
    model = quad_model("trained")
    constraint = ChanceConstraint(0.95, 0.1)
    x = _uniform(_gen(41), 6, *QUAD_BOX)
    u = _uniform(_gen(42), 6, [-1.0, -1.0], [1.0, 1.0])
    joint = constraint.verify(model, QUAD.barriers, x, u)
    p_each = 1 - 0.05 / 3
    for j, barrier in enumerate(QUAD.barriers):
        torch.testing.assert_close(joint.each[:, j], verify(model, barrier, x, u, p_each, 0.1).c)
    torch.testing.assert_close(joint.c, joint.each.max(-1).values)
    assert torch.equal(joint.admit, joint.c < 0) and joint.n_failed == 0
    one = constraint.verify(model, QUAD.barriers, x[0], u)  # one state against six actions
    torch.testing.assert_close(one.c, constraint.verify(model, QUAD.barriers, x[:1].expand(6, -1), u).c)
