"""Matrix variate GP over control-affine dynamics (thesis 2.6, after Dhiman et al.; DESIGN §2.1).

Prior (2.35): vec F(x) ~ GP(vec M0(x), κ(x, x')·B̄ ⊗ A), F(x) = [f(x) g(x)] ∈ R^{n×(1+m)}, with κ the ARD
squared-exponential kernel exp(−½(x−x')ᵀΛ⁻¹(x−x')) (gpytorch RBFKernel, Λ = diag(ℓ²)), A (n×n) and B̄
((1+m)×(1+m)) learned positive definite matrices and M0 a zero, constant or nominal prior mean. Observations
ẋ_i = F(x_i)ū_i + ε_i, ε_i ~ N(0, σ²A). With y_i = ẋ_i − M0(x_i)ū_i the rows of Y (k×n) and Ū (k×(1+m)):

    K = [κ(x_i, x_j)·ū_iᵀB̄ū_j] + σ²I                     (k×k, never kn×kn)
    C(x) = diag(κ(x, x_1..k))·Ū·B̄                         (k×(1+m))
    M_k(x) = M0(x) + YᵀK⁻¹C(x)                            (2.37)
    B_k(x, x') = κ(x, x')B̄ − C(x)ᵀK⁻¹C(x')                (2.37)-(2.38)
    log p(Y) = −½[n·log det K + k·log det A + tr(A⁻¹YᵀK⁻¹Y)] − (kn/2)·log 2π    (rows of Y ~ N(0, K ⊗ A))

Identifiability: only the product of the scales of σ_f², A and (B̄, σ²) enters the model, so the kernel's
outputscale σ_f² is fixed to 1 and, while training, tr A is held at its starting value (A = tr₀·Ã / tr Ã);
B̄ and σ² carry the scale.

Usage::

    gp = MatrixVariateGP(n=2, m=1, iterations=100, max_points=500).fit(X, U, Xdot)   # train + condition
    gp.fit_info, gp.num_points, gp.num_dropped, gp.kept_indices     # what training did and what was kept
    post = gp.posterior(x)                  # M (b, n, 1+m), B (b, 1+m, 1+m), A (n, n)
    jet = gp.jet(x)                         # + J, g, beta12, G for the CBC of relative degree 2
    gp2 = MatrixVariateGP.from_hyperparameters(lengthscale=[1.0, 2.0], A=torch.eye(2), Bbar=torch.eye(2),
                                               noise=1e-2, X=X, U=U, Xdot=Xdot)  # condition, no training

`fit` trains the hyperparameters by maximising log p(Y) plus the log densities of any gpytorch priors
(Adam or L-BFGS, a fixed iteration budget, the best iterate kept), from data-based starting values (or,
with warm_start=True, from the current ones), then conditions. `condition` only conditions. A step to a
non-finite objective or a non-factorisable K stops training with the best iterate kept
(`FitInfo.stopped_early`); if K cannot be factorised even at the starting point, `fit` raises a LinAlgError,
records `FitInfo.failed` and leaves the model as it was.
Without data the posterior is the prior (M = M0, B = B̄, g = 0, beta12 = B̄₀₀Λ⁻¹, G = 0).

Data budget: at most `max_points` transitions are kept (`kept_indices`, `num_dropped`), chosen by `selection`:
- "newest": the last `max_points` rows.
- "variance" (default): greedily, the point whose observation ẋ has the largest posterior variance given
  the points kept so far, d_p = K_pp − K_pS K_SS⁻¹ K_Sp, under the data-based starting values computed from
  all the data given (`fit`; training then starts from those of the kept data) or the current
  hyperparameters (`condition`, warm starts). Each pick adds log d_p to log det K_S, so this is the
  greedy maximiser of the information the kept data carry about F: regions the newer data do not cover (the
  seed data) are kept. It is a pivoted Cholesky of K built one column K[:, p] = κ(X, x_p)∘(ŪB̄ū_p) + σ²e_p at
  a time: O(max_points²·k) time, O(max_points·k) memory, K never formed; ties go to the lowest index.

Numerics: float64; the model owns its k×k Cholesky (torch.linalg.cholesky_ex, bounded jitter, then a clear
LinAlgError) and never enters gpytorch's linear-operator / iterative-solver path, so
gpytorch.settings.max_cholesky_size does not apply. Every cache (L⁻¹ in GEMM-ready blocks, K⁻¹Y) is
rebuilt in `_refresh` whenever data or hyperparameters change. Batched calls cost one (b×k)·(k×(1+m+n)k)
GEMM, chunked to bound memory.

The pieces live apart: `hyperparameters` (θ, its constraints and priors), `kernel` (κ, K and its
Cholesky factor) and `likelihood` (log p(Y) with its analytic gradient).
"""

import math
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple, Self

import torch
from gpytorch.constraints import Interval
from gpytorch.priors import Prior
from torch import Tensor

from safelearn.models.base import DTYPE, DynamicsModel, Jet, Posterior, drift_jacobian
from safelearn.models.hyperparameters import Hyperparameters, _as_matrix, _as_spd
from safelearn.models.kernel import cholesky, gram, rbf
from safelearn.models.likelihood import KroneckerLogLikelihood
from safelearn.models.selection import SELECTIONS, greedy_variance_indices

_BLOCK = 64  # column block of the triangular GEMM in posterior/jet
PriorMean = Callable[[Tensor], Tensor] | Tensor | None


class FitInfo(NamedTuple):
    """Outcome of `MatrixVariateGP.fit`: log p(Y) per datum (divided by kn) before and after training,
    optimiser iterations run, wall time, whether a non-finite or non-factorisable step stopped training early
    (the best iterate is kept), and whether the fit failed (K not factorisable at the starting point: `fit`
    raised, the log-likelihoods are NaN and the model kept its previous state)."""

    mll_initial: float
    mll_final: float
    iterations: int
    seconds: float
    stopped_early: bool
    failed: bool


def _symmetric(M: Tensor) -> Tensor:
    """½(M + Mᵀ) over the last two dimensions."""
    return 0.5 * (M + M.mT)


class MatrixVariateGP(DynamicsModel):
    """Matrix variate GP over F(x) = [f(x) g(x)] (module docstring for the maths).

    Args:
        n: state dimension.
        m: action dimension.
        prior_mean: M0 — None (zero), a constant (n, 1+m) tensor, or a torch-differentiable callable
            (b, n) -> (b, n, 1+m) (its drift Jacobian enters `Jet.J`).
        iterations: optimiser iterations per `fit` (0: condition only).
        optimizer: "adam" or "lbfgs" (torch.optim; L-BFGS uses a strong Wolfe line search).
        lr: learning rate (Adam) or initial step (L-BFGS).
        max_points: keep at most this many transitions; None keeps all.
        selection: which ones, "variance" (greedy by posterior variance) or "newest" (module docstring).
        warm_start: False (default): every `fit` starts from data-based values, so it depends on the data
            only and the fixed iteration budget regularises (with noiseless finite-difference targets the
            likelihood optimum is degenerate: σ² at its floor, lengthscales running off). True: start from
            the current hyperparameters once there are any (fitted or given).
        lengthscale_prior, noise_prior: optional gpytorch priors on ℓ and σ².
        lengthscale_constraint, noise_constraint: gpytorch constraints (defaults Positive, GreaterThan(1e-6)).
        chunk_elements: batches are processed in chunks of about this many floats per (b, ·, k) buffer.

    Attributes:
        fit_info: the last `FitInfo` (None before the first `fit`; also set when `fit` raises).
        kept_indices: (num_points,) ascending rows of the data last given to `fit`/`condition` that were kept.
        num_dropped: how many rows of that data were not kept.
    """

    def __init__(
        self,
        n: int,
        m: int,
        prior_mean: PriorMean = None,
        *,
        iterations: int = 100,
        optimizer: str = "adam",
        lr: float = 0.1,
        max_points: int | None = None,
        selection: str = "variance",
        warm_start: bool = False,
        lengthscale_prior: Prior | None = None,
        noise_prior: Prior | None = None,
        lengthscale_constraint: Interval | None = None,
        noise_constraint: Interval | None = None,
        chunk_elements: int = 2**19,
    ) -> None:
        for name, value, low in (("n", n, 1), ("m", m, 1), ("iterations", iterations, 0)):
            if not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}; got {value!r}")
        if optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs'; got {optimizer!r}")
        if not (lr > 0 and math.isfinite(lr)):
            raise ValueError(f"lr must be positive and finite; got {lr!r}")
        if max_points is not None and (not isinstance(max_points, int) or max_points < 1):
            raise ValueError(f"max_points must be None or an int >= 1; got {max_points!r}")
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}; got {selection!r}")
        if isinstance(prior_mean, Tensor):
            prior_mean = _as_matrix(prior_mean, "prior_mean", (n, 1 + m))
        elif prior_mean is not None and not callable(prior_mean):
            raise ValueError(f"prior_mean must be None, an (n, 1+m) tensor or a callable; got {prior_mean!r}")
        self.n, self.m = n, m
        self.prior_mean = prior_mean
        self.iterations, self.optimizer, self.lr = iterations, optimizer, lr
        self.max_points, self.selection = max_points, selection
        self.warm_start, self.chunk_elements = warm_start, chunk_elements
        self.hyper = Hyperparameters(
            n, m, lengthscale_prior, lengthscale_constraint, noise_prior, noise_constraint
        )
        self.has_hyperparameters = False
        self.fit_info: FitInfo | None = None
        self.X_train = torch.zeros(0, n, dtype=DTYPE)
        self.U_train = torch.zeros(0, m, dtype=DTYPE)
        self.Xdot_train = torch.zeros(0, n, dtype=DTYPE)
        self.kept_indices = torch.zeros(0, dtype=torch.long)  # rows of the last data given that were kept
        self.num_dropped = 0  # rows of the last data given that were not
        self._refresh()

    # ----------------------------------------------------------------------------------------------- building
    @classmethod
    def from_hyperparameters(
        cls,
        lengthscale: Tensor | Sequence[float],
        A: Tensor | Sequence,
        Bbar: Tensor | Sequence,
        noise: float,
        prior_mean: PriorMean = None,
        X: Tensor | None = None,
        U: Tensor | None = None,
        Xdot: Tensor | None = None,
        **kwargs,
    ) -> Self:
        """A model with the given hyperparameters (n = len(A), m = len(Bbar) − 1), conditioned on the data if
        given (no training); further keyword arguments go to the constructor."""
        n = torch.as_tensor(A).shape[0]
        m = torch.as_tensor(Bbar).shape[0] - 1
        model = cls(n, m, prior_mean, **kwargs)
        model.set_hyperparameters(lengthscale, A, Bbar, noise)
        if X is not None or U is not None or Xdot is not None:
            model.condition(X, U, Xdot)
        return model

    def set_hyperparameters(
        self,
        lengthscale: Tensor | Sequence[float],
        A: Tensor | Sequence,
        Bbar: Tensor | Sequence,
        noise: float,
    ) -> Self:
        """Set ℓ (n,) > 0, A (n, n) and B̄ (1+m, 1+m) symmetric positive definite, σ² > 0; re-condition."""
        ell = _as_matrix(lengthscale, "lengthscale", (self.n,))
        if (ell <= 0).any():
            raise ValueError(f"lengthscale must be positive; got {ell.tolist()}")
        A = _as_spd(A, "A", self.n)
        Bbar = _as_spd(Bbar, "Bbar", 1 + self.m)
        lower = float(self.hyper.raw_noise_constraint.lower_bound)
        if not (math.isfinite(noise) and noise > lower):
            raise ValueError(f"noise must be finite and > {lower:g} (the noise constraint); got {noise!r}")
        self.hyper.set(ell, A, Bbar, noise)
        self.has_hyperparameters = True
        self._refresh()
        return self

    def fit(self, X: Tensor, U: Tensor, Xdot: Tensor) -> Self:
        """Choose the kept transitions of (X (k, n), U (k, m), Xdot (k, n)), train the hyperparameters on them
        by log p(Y) + log priors, then condition. Records `fit_info` (seconds include the selection).

        Raises:
            torch.linalg.LinAlgError: K is not factorisable at the starting hyperparameters; `fit_info.failed`
                is then True and the model keeps its previous hyperparameters and data.
        """
        start = time.perf_counter()
        X, U, Xdot = self._check_data(X, U, Xdot)
        previous = (self._state(), self.has_hyperparameters)
        cold = not (self.warm_start and self.has_hyperparameters)
        if cold:
            self._initialise_from_data(X, U, Xdot)  # the selection runs under these
        keep = self._select(X, U)
        Xk, Uk, Xdotk = X[keep], U[keep], Xdot[keep]
        if cold and keep.numel() < X.shape[0]:
            self._initialise_from_data(Xk, Uk, Xdotk)  # training starts from the kept data's values
        Ubar, Y = self._targets(Xk, Uk, Xdotk)
        scale = 1.0 / (Xk.shape[0] * self.n)
        try:
            with torch.no_grad():
                mll_initial = float(self._log_marginal_likelihood(Xk, Ubar, Y)) * scale
            if not math.isfinite(mll_initial):
                raise torch.linalg.LinAlgError(f"log p(Y) is {mll_initial}")
        except torch.linalg.LinAlgError as err:
            self.hyper.load_state_dict(previous[0])
            self.has_hyperparameters = previous[1]
            self.fit_info = FitInfo(math.nan, math.nan, 0, time.perf_counter() - start, True, True)
            raise torch.linalg.LinAlgError(
                f"MatrixVariateGP.fit failed at the starting hyperparameters on {Xk.shape[0]} transitions "
                f"({err}); the model keeps its previous state"
            ) from err
        best = (mll_initial + float(self.hyper.log_prior().detach()) * scale, self._state())
        params = [p for p in self.hyper.parameters() if p.requires_grad]
        if self.optimizer == "adam":
            opt = torch.optim.Adam(params, lr=self.lr)
        else:
            opt = torch.optim.LBFGS(
                params, lr=self.lr, max_iter=self.iterations, line_search_fn="strong_wolfe"
            )

        def closure() -> Tensor:
            nonlocal best
            opt.zero_grad()
            objective = (self._log_marginal_likelihood(Xk, Ubar, Y) + self.hyper.log_prior()) * scale
            if not torch.isfinite(objective):
                raise torch.linalg.LinAlgError(f"the training objective is {float(objective)}")
            if float(objective.detach()) > best[0]:
                best = (float(objective.detach()), self._state())
            (-objective).backward()
            return -objective

        steps, stopped = 0, False
        try:  # a non-finite or non-factorisable step ends training; the best hyperparameters seen are kept
            if self.optimizer == "adam":
                for _ in range(self.iterations):
                    opt.step(closure)
                    steps += 1
            elif self.iterations > 0:
                opt.step(closure)
        except torch.linalg.LinAlgError:
            stopped = True
        if self.optimizer == "lbfgs":
            steps = int(opt.state[params[0]].get("n_iter", 0))
        self.hyper.load_state_dict(best[1])
        self.has_hyperparameters = True
        self._condition(X, U, Xdot, keep)
        mll_final = float(self.log_marginal_likelihood()) * scale
        self.fit_info = FitInfo(mll_initial, mll_final, steps, time.perf_counter() - start, stopped, False)
        return self

    def condition(self, X: Tensor, U: Tensor, Xdot: Tensor) -> Self:
        """Condition on (X (k, n), U (k, m), Xdot (k, n)) at the current hyperparameters (no training), keeping
        at most `max_points` transitions chosen by `selection`."""
        X, U, Xdot = self._check_data(X, U, Xdot)
        self._condition(X, U, Xdot, self._select(X, U))
        return self

    def _condition(self, X: Tensor, U: Tensor, Xdot: Tensor, keep: Tensor) -> None:
        """Store the kept rows (indexing copies: no aliasing) and refresh the caches."""
        self.X_train, self.U_train, self.Xdot_train = X[keep], U[keep], Xdot[keep]
        self.kept_indices, self.num_dropped = keep, X.shape[0] - keep.numel()
        self._refresh()

    def _select(self, X: Tensor, U: Tensor) -> Tensor:
        """Ascending indices of the rows of X (k, n), U (k, m) to keep (module docstring, data budget)."""
        k = X.shape[0]
        if self.max_points is None or k <= self.max_points:
            return torch.arange(k)
        if self.selection == "newest":
            return torch.arange(k - self.max_points, k)
        h = self.hyper
        with torch.no_grad():
            Ubar = torch.cat([torch.ones_like(U[:, :1]), U], dim=1)
            return greedy_variance_indices(X, Ubar, h.lengthscale, h.Bbar, float(h.noise), self.max_points)

    # ------------------------------------------------------------------------------------------- properties
    @property
    def num_points(self) -> int:
        """Number k of transitions conditioned on."""
        return self.X_train.shape[0]

    @property
    def lengthscale(self) -> Tensor:
        """(n,) ARD lengthscales ℓ."""
        return self._ell.clone()

    @property
    def A(self) -> Tensor:
        """(n, n) row covariance A."""
        return self._A.clone()

    @property
    def Bbar(self) -> Tensor:
        """(1+m, 1+m) prior column covariance B̄."""
        return self._Bbar.clone()

    @property
    def noise(self) -> float:
        """Observation noise σ² (noise covariance σ²A)."""
        return self._noise

    outputscale: float = 1.0  # σ_f², fixed (identifiability)

    # ------------------------------------------------------------------------------------------ likelihood
    def log_marginal_likelihood(self) -> Tensor:
        """log p(Y) of the conditioned data at the current hyperparameters (a 0-d tensor)."""
        if self.num_points == 0:
            raise ValueError("log_marginal_likelihood needs data: call fit or condition first")
        with torch.no_grad():
            return self._log_marginal_likelihood(self.X_train, *self._targets(*self._data()))

    def _log_marginal_likelihood(self, X: Tensor, Ubar: Tensor, Y: Tensor) -> Tensor:
        """log p(Y) = log N(vec Y; 0, K ⊗ A), differentiable in the hyperparameters."""
        h = self.hyper
        return KroneckerLogLikelihood.apply(h.lengthscale, h.Bbar, h.noise, h.A, X, Ubar, Y)

    # ------------------------------------------------------------------------------------------ posterior
    def posterior(self, x: Tensor) -> Posterior:
        """M_k(x) (b, n, 1+m) and B_k(x, x) (b, 1+m, 1+m), (2.37)-(2.38), for states x (b, n)."""
        x = self._check_states(x, "x")
        n, c = self.n, 1 + self.m
        Ms, Bs = [], []
        for xb in torch.split(x, self._chunk(c)):
            kx = self._kx(xb)  # (b, k)
            gram = xb.new_zeros(len(xb), c, c)
            for e, _, H_post in self._blocks:
                V = (kx[:, :e] @ H_post).view(len(xb), c, -1)  # a column block of L⁻¹C(x)
                gram.baddbmm_(V, V.mT)
            Bs.append(_symmetric(self._Bbar - gram))
            Ms.append(self._prior_mean(xb) + (kx @ self._P[:, : n * c]).view(len(xb), n, c))
        return Posterior(torch.cat(Ms), torch.cat(Bs), self._A.clone())

    def mean(self, x: Tensor) -> Tensor:
        """M_k(x) (b, n, 1+m) alone, (2.37): one (b×k)·(k×n(1+m)) product, no covariance (model rollouts)."""
        x = self._check_states(x, "x")
        n, c = self.n, 1 + self.m
        Ms = [
            self._prior_mean(xb) + (self._kx(xb) @ self._P[:, : n * c]).view(len(xb), n, c)
            for xb in torch.split(x, self._chunk(1))
        ]
        return torch.cat(Ms) if Ms else x.new_zeros(0, n, c)

    def cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        """B_k(x1_i, x2_j) = κ(x1_i, x2_j)B̄ − C(x1_i)ᵀK⁻¹C(x2_j), shape (q1, q2, 1+m, 1+m)."""
        x1, x2 = self._check_states(x1, "x1"), self._check_states(x2, "x2")
        c, k = 1 + self.m, self.num_points
        V1, V2 = ((self._kx(z) @ self._H_post).view(len(z), c, k) for z in (x1, x2))
        kappa = rbf((x1 - self._center) / self._ell, (x2 - self._center) / self._ell)  # (q1, q2)
        return kappa[:, :, None, None] * self._Bbar - torch.einsum("pjk,qlk->pqjl", V1, V2)

    def jet(self, x: Tensor) -> Jet:
        """Posterior moments and their derivatives at x (b, n), DESIGN §2.3, vectorised over the batch.

        With s = κ(x, x_1..k)∘w, w = ŪB̄e0, D_d = ∂(C(x)e0)/∂x_d = −s∘(x_d − X_d)/ℓ_d² and L the Cholesky
        factor of K, the rows of V = [L⁻¹C(x), L⁻¹D] (c + n, k) give every term through their Gram matrix:
        B = B̄ − (L⁻¹C)ᵀ(L⁻¹C), G = −(L⁻¹D)ᵀ(L⁻¹C), g = Ge0, beta12 = B̄₀₀Λ⁻¹ − (L⁻¹D)ᵀ(L⁻¹D), and
        J = ∂(M0 e0)/∂x + YᵀK⁻¹D. V is built in column blocks (L⁻ᵀ is triangular) and its Gram accumulated.
        """
        x = self._check_states(x, "x")
        n, c = self.n, 1 + self.m
        prior_beta12 = torch.diag(self._Bbar[0, 0] / self._ell.square())
        parts: list[list[Tensor]] = [[] for _ in Jet._fields]
        for xb in torch.split(x, self._chunk(c + n)):
            xs = (xb - self._center) / self._ell.square()  # (b, n) centred: fewer digits lost in x_d − X_d
            kx = self._kx(xb)  # (b, k)
            gram = xb.new_zeros(len(xb), c + n, c + n)
            for e, H, _ in self._blocks:  # a column block of V
                V = (kx[:, :e] @ H).view(len(xb), c + n, -1)  # rows: L⁻¹C(x)e_j, then L⁻¹(s∘X_d)/ℓ_d²
                V[:, c:].addcmul_(xs[:, :, None], V[:, :1], value=-1.0)  # rows c.. become L⁻¹D_d
                gram.baddbmm_(V, V.mT)  # (b, c+n, c+n)
            G = -gram[:, c:, :c]  # (b, n, c)
            rest = kx @ self._P  # (b, n·c + n + n²)
            sa = rest[:, n * c : n * c + n]  # Σ_i s_i α_ia
            saX = rest[:, n * c + n :].reshape(len(xb), n, n)  # Σ_i s_i α_ia X_id / ℓ_d²
            chunk = Jet(
                M=self._prior_mean(xb) + rest[:, : n * c].reshape(len(xb), n, c),
                B=_symmetric(self._Bbar - gram[:, :c, :c]),
                A=self._A,
                J=self._prior_jacobian(xb) + saX - sa[:, :, None] * xs[:, None, :],
                g=G[:, :, 0],
                beta12=_symmetric(prior_beta12 - gram[:, c:, c:]),
                G=G,
            )
            for store, value in zip(parts, chunk, strict=True):
                store.append(value)
        return Jet(
            *(
                torch.cat(p) if name != "A" else self._A.clone()
                for name, p in zip(Jet._fields, parts, strict=True)
            )
        )

    # ------------------------------------------------------------------------------------------ internals
    @torch.no_grad()
    def _refresh(self) -> None:
        """Recompute every cache from the data and hyperparameters (the one place where they are refreshed).

        L⁻¹ diag(w) κ(x, X) is linear in κ(x, X), so each batched quantity is one GEMM κ(x, X) @ H with
        H = [diag(w_j) L⁻ᵀ]_j (k, (c+n)·k) for w_j ∈ {ŪB̄e_j}_j ∪ {w∘X_d/ℓ_d²}_d, plus κ(x, X) @ P with
        P = [α ⊗ ŪB̄, w∘α, (w∘α) ⊗ X/ℓ²] for the mean and its Jacobian (α = K⁻¹Y, X centred).
        """
        h = self.hyper
        self._ell, self._A, self._Bbar = h.lengthscale.clone(), h.A.clone(), h.Bbar.clone()
        self._noise = float(h.noise)
        n, c, k = self.n, 1 + self.m, self.num_points
        if k == 0:  # the prior: every feature block is empty
            self._center = torch.zeros(n, dtype=DTYPE)
            self._Xs = torch.zeros(0, n, dtype=DTYPE)
            self._H_post = torch.zeros(0, 0, dtype=DTYPE)
            self._blocks = []
            self._P = torch.zeros(0, n * c + n + n * n, dtype=DTYPE)
            return
        X, U, Xdot = self._data()
        Ubar, Y = self._targets(X, U, Xdot)
        self._center = X.mean(0)
        Xc = X - self._center
        self._Xs = Xc / self._ell
        L = cholesky(gram(X, Ubar, self._ell, self._Bbar, self._noise)[0], "the k×k Gram matrix K")
        Linv = torch.linalg.solve_triangular(L, torch.eye(k, dtype=DTYPE), upper=False)
        alpha = torch.cholesky_solve(Y, L)  # (k, n) K⁻¹Y
        W = Ubar @ self._Bbar  # (k, c)
        w = W[:, 0]
        scales = torch.cat([W, w[:, None] * Xc / self._ell.square()], dim=1)  # (k, c + n)
        H = scales[:, :, None] * Linv.T[:, None, :]  # (k, c+n, k): H[i', j, i] = w_j[i'] (L⁻¹)[i, i']
        self._H_post = H[:, :c].reshape(k, c * k)
        # L⁻ᵀ is upper triangular: output column block [s, e) only needs κ(x, X)[:, :e] (~40% fewer flops)
        self._blocks = [
            (e, H[:e, :, s:e].reshape(e, (c + n) * (e - s)), H[:e, :c, s:e].reshape(e, c * (e - s)))
            for s, e in ((s, min(s + _BLOCK, k)) for s in range(0, k, _BLOCK))
        ]
        wa = w[:, None] * alpha  # (k, n)
        self._P = torch.cat(
            [
                (alpha[:, :, None] * W[:, None, :]).reshape(k, n * c),  # M_k − M0 = κ(x, X) @ this
                wa,
                (wa[:, :, None] * (Xc / self._ell.square())[:, None, :]).reshape(k, n * n),
            ],
            dim=1,
        )

    def _chunk(self, blocks: int) -> int:
        """States per chunk so that a (b, blocks, k) buffer holds about `chunk_elements` floats."""
        return max(1, self.chunk_elements // max(1, blocks * self.num_points))

    def _kx(self, x: Tensor) -> Tensor:
        """κ(x, X_train), (b, k)."""
        return rbf((x - self._center) / self._ell, self._Xs)

    def _prior_mean(self, x: Tensor) -> Tensor:
        """M0(x), (b, n, 1+m)."""
        shape = (x.shape[0], self.n, 1 + self.m)
        if self.prior_mean is None:
            return x.new_zeros(shape)
        if isinstance(self.prior_mean, Tensor):
            return self.prior_mean.expand(shape).clone()
        out = self.prior_mean(x)
        if tuple(out.shape) != shape:
            raise ValueError(f"prior_mean(x) must have shape {shape}; got {tuple(out.shape)}")
        return out.to(DTYPE)

    def _prior_jacobian(self, x: Tensor) -> Tensor:
        """∂(M0(x)e0)/∂x, (b, n, n)."""
        if self.prior_mean is None or isinstance(self.prior_mean, Tensor):
            return x.new_zeros(x.shape[0], self.n, self.n)
        with torch.enable_grad():
            return drift_jacobian(lambda z: self.prior_mean(z)[:, :, 0], x).detach()

    def _targets(self, X: Tensor, U: Tensor, Xdot: Tensor) -> tuple[Tensor, Tensor]:
        """Ū (k, 1+m) and Y = Ẋ − M0(X)ū row-wise (k, n)."""
        Ubar = torch.cat([torch.ones_like(U[:, :1]), U], dim=1)
        with torch.no_grad():
            Y = Xdot - (self._prior_mean(X) @ Ubar[:, :, None]).squeeze(-1)
        return Ubar, Y

    def _data(self) -> tuple[Tensor, Tensor, Tensor]:
        return self.X_train, self.U_train, self.Xdot_train

    def _state(self) -> dict[str, Tensor]:
        return {key: value.detach().clone() for key, value in self.hyper.state_dict().items()}

    @torch.no_grad()
    def _initialise_from_data(self, X: Tensor, U: Tensor, Xdot: Tensor) -> None:
        """ℓ = per-dimension spread of X; B̄ = I / mean ‖ū‖² (so ūᵀB̄ū ≈ 1); A = YᵀY/k; σ² = 1e-2."""
        k = X.shape[0]
        spread = X.std(0) if k > 1 else torch.ones(self.n, dtype=DTYPE)
        ell = torch.where(spread > 1e-8, spread, torch.ones_like(spread))
        Ubar, Y = self._targets(X, U, Xdot)
        Bbar = torch.eye(1 + self.m, dtype=DTYPE) / Ubar.square().sum(1).mean()
        A = Y.T @ Y / k
        A = A + (1e-3 * A.diagonal().mean() + 1e-8) * torch.eye(self.n, dtype=DTYPE)
        lower = float(self.hyper.raw_noise_constraint.lower_bound)
        self.hyper.set(ell, A, Bbar, max(1e-2, 10.0 * lower))
        self.has_hyperparameters = True

    def _check_data(self, X: Tensor, U: Tensor, Xdot: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """float64 (k, n), (k, m), (k, n) finite data with k >= 1."""
        arrays = []
        for name, value, width in (("X", X, self.n), ("U", U, self.m), ("Xdot", Xdot, self.n)):
            if value is None:
                raise ValueError(f"{name} is required")
            t = torch.as_tensor(value, dtype=DTYPE)
            if t.ndim != 2 or t.shape[1] != width:
                raise ValueError(f"{name} must have shape (k, {width}); got {tuple(t.shape)}")
            if t.shape[0] == 0:
                raise ValueError(f"{name} is empty: at least one transition is needed")
            if not torch.isfinite(t).all():
                raise ValueError(
                    f"{name} must be finite; it has {int((~torch.isfinite(t)).sum())} non-finite entries"
                )
            arrays.append(t)
        if len({t.shape[0] for t in arrays}) != 1:
            raise ValueError(
                f"X, U, Xdot must have the same number of rows; got {[t.shape[0] for t in arrays]}"
            )
        return arrays[0], arrays[1], arrays[2]

    def _check_states(self, x: Tensor, name: str) -> Tensor:
        """float64 (b, n) states (non-finite entries propagate to NaN moments, which callers reject)."""
        t = torch.as_tensor(x, dtype=DTYPE)
        if t.ndim != 2 or t.shape[1] != self.n:
            raise ValueError(f"{name} must have shape (batch, {self.n}); got {tuple(t.shape)}")
        return t
