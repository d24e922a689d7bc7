"""Matrix variate GP over control-affine dynamics (thesis 2.6, after Dhiman et al.; DESIGN §2.1).

Prior (2.35): vec F(x) ~ GP(vec M0(x), κ(x, x')·B̄ ⊗ A), F(x) = [f(x) g(x)] ∈ R^{n×(1+m)}, with κ the ARD
squared-exponential kernel exp(−½(x−x')ᵀΛ⁻¹(x−x')) (gpytorch RBFKernel, Λ = diag(ℓ²)), A (n×n) and B̄
((1+m)×(1+m)) learned positive definite matrices and M0 a zero, constant or nominal prior mean. Observations
ẋ_i = F(x_i)ū_i + ε_i, ε_i ~ N(0, σ²A); with y_i = ẋ_i − M0(x_i)ū_i the rows of Y (k×n) are jointly
N(0, K ⊗ A), K = [κ(x_i, x_j)·ū_iᵀB̄ū_j] + σ²I (k×k, never kn×kn), and the posterior M_k, B_k (2.37)-(2.38)
is that of `posterior.ConditionedGP`. Identifiability: only the product of the scales of σ_f², A and (B̄, σ²)
enters, so σ_f² = 1 and B̄'s scale is tied to the data: the mean signal variance ū_iᵀB̄ū_i over the training
data is about 1 and σ² is the noise-to-signal ratio (`hyperparameters`).

Usage::

    gp = MatrixVariateGP(n=2, m=1, max_points=500).fit(X, U, Xdot)   # train (MAP, L-BFGS) + condition
    gp.fit(X2, U2, Xdot2)                   # a refit on grown data starts from the last fit's values
    gp.fit_info, gp.num_points, gp.num_dropped, gp.kept_indices     # what training did and what was kept
    post = gp.posterior(x)                  # M (b, n, 1+m), B (b, 1+m, 1+m), A (n, n)
    jet = gp.jet(x)                         # + J, g, beta12, G for the CBC of relative degree 2
    gp2 = MatrixVariateGP.from_hyperparameters(lengthscale=[1.0, 2.0], A=torch.eye(2), Bbar=torch.eye(2),
                                               noise=1e-2, X=X, U=U, Xdot=Xdot)  # condition, no training

`fit` trains the hyperparameters by maximising log p(Y) plus the log densities of the gpytorch priors, a MAP
problem made well-posed by a floor on the noise-to-signal ratio σ² and a lengthscale prior and solved to
convergence by L-BFGS (`training`), then conditions. The first fit starts from data-based values
(`Hyperparameters.initialise`: ℓ = twice the spread of X, σ² on its floor); with warm_start (the default) every
later fit starts from the current hyperparameters, re-expressed in the units of the new data (an unchanged
model), so a refit on grown data takes a few iterations. `condition` only conditions. A step to a
non-finite objective or a non-factorisable K stops training with the best iterate kept
(`FitInfo.stopped_early`); if K cannot be factorised even at the starting point, `fit` raises a LinAlgError,
records `FitInfo.failed` and leaves the model as it was.

Data budget: at most `max_points` transitions are kept (`kept_indices`, `num_dropped`), chosen by `selection`
("variance", the default: greedy by posterior variance, or "newest"; `selection`), under the data-based
starting values of all the data given (a first `fit`) or the current hyperparameters (`condition`, warm fits).
A `condition` on data that only appends rows to the last data given (the exploration loop between refits) is
incremental (`incremental`, the default): it selects among the kept rows and the appended ones, so its cost
does not grow with the data; a `fit`, or any other data, selects among all rows again.

Numerics: float64; the model owns its k×k Cholesky (torch.linalg.cholesky_ex, bounded jitter, then a clear
LinAlgError) and never enters gpytorch's linear-operator / iterative-solver path, so
gpytorch.settings.max_cholesky_size does not apply. The conditioned posterior is rebuilt in `_refresh`
whenever data or hyperparameters change.

The pieces live apart: `hyperparameters` (θ in units of the data, its constraints and priors), `training`
(the MAP problem and its solver), `selection` (the data budget), `posterior` (the conditioned posterior and
its jet), `kernel` (κ, K and its Cholesky factor) and `likelihood` (log p(Y) with its analytic gradient).
"""

import math
import time
from collections.abc import Sequence
from typing import Self

import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.priors import Prior
from torch import Tensor

from safelearn.errors import ArgumentError
from safelearn.models.base import DTYPE, DynamicsModel, Jet, Posterior, check_states, check_transitions
from safelearn.models.hyperparameters import (
    NOISE_FLOOR,
    Hyperparameters,
    _as_matrix,
    _as_spd,
    default_lengthscale_prior,
)
from safelearn.models.likelihood import KroneckerLogLikelihood
from safelearn.models.posterior import ConditionedGP, PriorMean, prior_mean_at
from safelearn.models.selection import SELECTIONS, appended_rows, kept_rows
from safelearn.models.training import OPTIMIZERS, FitInfo, Settings, maximise


def _priors(prior_mean: PriorMean, lengthscale_prior: Prior | str | None, n: int, m: int) -> tuple:
    """The checked prior mean M0 and the lengthscale prior ("default": `default_lengthscale_prior`)."""
    if isinstance(prior_mean, Tensor):
        prior_mean = _as_matrix(prior_mean, "prior_mean", (n, 1 + m))
    elif prior_mean is not None and not callable(prior_mean):
        raise ArgumentError(f"prior_mean must be None, an (n, 1+m) tensor or a callable; got {prior_mean!r}")
    if isinstance(lengthscale_prior, str):
        if lengthscale_prior != "default":
            raise ArgumentError(
                f"lengthscale_prior must be a gpytorch Prior, None or 'default'; got {lengthscale_prior!r}"
            )
        lengthscale_prior = default_lengthscale_prior()
    return prior_mean, lengthscale_prior


class MatrixVariateGP(DynamicsModel):
    """Matrix variate GP over F(x) = [f(x) g(x)] (module docstring for the maths).

    Args:
        n: state dimension.
        m: action dimension.
        prior_mean: M0 — None (zero), a constant (n, 1+m) tensor, or a torch-differentiable callable
            (b, n) -> (b, n, 1+m) (its drift Jacobian enters `Jet.J`).
        iterations: the L-BFGS safety cap on iterations per `fit` (it stops on its tolerances long before), or
            the Adam steps per `fit`; 0: condition only.
        optimizer: "lbfgs" (default: to convergence, `training`) or "adam" (a fixed budget of steps).
        lr: L-BFGS's initial step (default 1) or Adam's learning rate (default 0.1).
        tolerance_grad, tolerance_change: L-BFGS stops when the largest gradient entry of the per-datum
            objective is below tolerance_grad, or the objective or the step change by less than
            tolerance_change.
        max_points: keep at most this many transitions; None keeps all.
        selection: which ones, "variance" (greedy by posterior variance) or "newest" (module docstring).
        incremental: True (default): `condition` on data that extends the last data given (rows appended)
            selects greedily among the kept rows and the appended ones, not among all rows (module docstring,
            data budget); False: every `condition` selects among all rows.
        warm_start: True (default): a `fit` starts from the current hyperparameters once there are any
            (fitted or given), so refits on grown data converge in a few iterations; the first fit starts
            from data-based values. False: every fit starts from data-based values.
        lengthscale_prior: gpytorch prior on ℓ/s_x, the lengthscales in units of the spread s_x of the
            training states (default `default_lengthscale_prior`; None: no prior).
        noise_floor: the lower bound of σ², the noise-to-signal variance ratio (default 1e-6: the noise
            standard deviation is at least 0.1% of the signal's; why this value: `NOISE_FLOOR`).
        noise_prior: optional gpytorch prior on σ².
        lengthscale_constraint: gpytorch constraint on ℓ/s_x (default Positive).
        noise_constraint: gpytorch constraint on σ² (default GreaterThan(noise_floor); if given, its lower
            bound is the floor).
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
        iterations: int = 1000,
        optimizer: str = "lbfgs",
        lr: float | None = None,
        tolerance_grad: float = 1e-5,
        tolerance_change: float = 1e-9,
        max_points: int | None = None,
        selection: str = "variance",
        incremental: bool = True,
        warm_start: bool = True,
        lengthscale_prior: Prior | str | None = "default",
        noise_floor: float = NOISE_FLOOR,
        noise_prior: Prior | None = None,
        lengthscale_constraint: Interval | None = None,
        noise_constraint: Interval | None = None,
        chunk_elements: int = 2**19,
    ) -> None:
        for name, value, low in (("n", n, 1), ("m", m, 1), ("iterations", iterations, 0)):
            if not isinstance(value, int) or value < low:
                raise ArgumentError(f"{name} must be an int >= {low}; got {value!r}")
        if optimizer not in OPTIMIZERS:
            raise ArgumentError(f"optimizer must be one of {OPTIMIZERS}; got {optimizer!r}")
        lr = (1.0 if optimizer == "lbfgs" else 0.1) if lr is None else lr
        for name, value in (
            ("lr", lr),
            ("tolerance_grad", tolerance_grad),
            ("tolerance_change", tolerance_change),
            ("noise_floor", noise_floor),
        ):
            if not (value > 0 and math.isfinite(value)):
                raise ArgumentError(f"{name} must be positive and finite; got {value!r}")
        if max_points is not None and (not isinstance(max_points, int) or max_points < 1):
            raise ArgumentError(f"max_points must be None or an int >= 1; got {max_points!r}")
        if selection not in SELECTIONS:
            raise ArgumentError(f"selection must be one of {SELECTIONS}; got {selection!r}")
        self.n, self.m = n, m
        self.prior_mean, lengthscale_prior = _priors(prior_mean, lengthscale_prior, n, m)
        self.settings = Settings(optimizer, iterations, lr, tolerance_grad, tolerance_change)
        self.max_points, self.selection, self.incremental = max_points, selection, bool(incremental)
        self.warm_start, self.chunk_elements = warm_start, chunk_elements
        noise_constraint = noise_constraint or GreaterThan(noise_floor)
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
        self._given: tuple[Tensor, Tensor, Tensor] | None = None  # that data, while its selection holds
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
            raise ArgumentError(f"lengthscale must be positive; got {ell.tolist()}")
        A = _as_spd(A, "A", self.n)
        Bbar = _as_spd(Bbar, "Bbar", 1 + self.m)
        lower = float(self.hyper.raw_noise_constraint.lower_bound)
        if not (math.isfinite(noise) and noise > lower):
            raise ArgumentError(f"noise must be finite and > {lower:g} (the noise constraint); got {noise!r}")
        self.hyper.set(ell, A, Bbar, noise)
        self.has_hyperparameters = True
        self._given = None  # the kept rows were chosen under other hyperparameters: the next selection is new
        self._refresh()
        return self

    def fit(self, X: Tensor, U: Tensor, Xdot: Tensor) -> Self:
        """Choose the kept transitions of (X (k, n), U (k, m), Xdot (k, n)), train the hyperparameters on them
        by log p(Y) + log priors (`training`), then condition. Records `fit_info`.

        Raises:
            torch.linalg.LinAlgError: K is not factorisable at the starting hyperparameters; `fit_info.failed`
                is then True and the model keeps its previous hyperparameters and data.
        """
        start = time.perf_counter()
        X, U, Xdot = check_transitions(X, U, Xdot, self.n, self.m)
        previous = (self._state(), self.has_hyperparameters)
        cold = not (self.warm_start and self.has_hyperparameters)
        if cold:
            self.hyper.initialise(X, *self._targets(X, U, Xdot))  # the selection runs under these
        keep = self._select(X, U)
        Xk, (Ubar, Y) = X[keep], self._targets(X[keep], U[keep], Xdot[keep])
        if cold:
            self.hyper.initialise(Xk, Ubar, Y)  # training starts from the kept data's values
        else:
            self.hyper.standardise(Xk, Ubar, Y)  # the same model, in the units of the kept data
        scale = 1.0 / (Xk.shape[0] * self.n)

        def objective() -> Tensor:  # J = (log p(Y) + Σ log p(θ)) / (kn)
            return (self._log_marginal_likelihood(Xk, Ubar, Y) + self.hyper.log_prior()) * scale

        prior_initial = float(self.hyper.log_prior().detach()) * scale
        try:
            result = maximise(self.hyper, objective, self.settings)
        except torch.linalg.LinAlgError as err:
            self.hyper.load_state_dict(previous[0])
            self.has_hyperparameters = previous[1]
            self.fit_info = FitInfo(math.nan, math.nan, 0, time.perf_counter() - start, True, True)
            raise torch.linalg.LinAlgError(
                f"MatrixVariateGP.fit failed at the starting hyperparameters on {Xk.shape[0]} transitions "
                f"({err}); the model keeps its previous state"
            ) from err
        self.has_hyperparameters = True
        self._condition(X, U, Xdot, keep)
        mll_final = result.final - float(self.hyper.log_prior().detach()) * scale
        self.fit_info = FitInfo(
            result.initial - prior_initial,
            mll_final,
            result.iterations,
            time.perf_counter() - start,
            result.stopped_early,
            False,
            result.converged,
            result.evaluations,
            result.grad_norm,
        )
        return self

    def condition(self, X: Tensor, U: Tensor, Xdot: Tensor) -> Self:
        """Condition on (X (k, n), U (k, m), Xdot (k, n)) at the current hyperparameters (no training), keeping
        at most `max_points` transitions chosen by `selection`."""
        X, U, Xdot = check_transitions(X, U, Xdot, self.n, self.m)
        candidates = appended_rows(self._given, self.kept_indices, (X, U, Xdot)) if self.incremental else None
        self._condition(X, U, Xdot, self._select(X, U, candidates))
        return self

    def _condition(self, X: Tensor, U: Tensor, Xdot: Tensor, keep: Tensor) -> None:
        """Store the kept rows (indexing copies: no aliasing) and refresh the caches."""
        self.X_train, self.U_train, self.Xdot_train = X[keep], U[keep], Xdot[keep]
        self.kept_indices, self.num_dropped = keep, X.shape[0] - keep.numel()
        self._given = (X.clone(), U.clone(), Xdot.clone())
        self._refresh()

    def _select(self, X: Tensor, U: Tensor, candidates: Tensor | None = None) -> Tensor:
        """Ascending indices of the rows of X (k, n), U (k, m) to keep, chosen among ``candidates`` (ascending
        row indices; None: all rows) by `selection` under the current hyperparameters (`kept_rows`)."""
        h = self.hyper
        with torch.no_grad():
            rule = (self.selection, h.lengthscale, h.Bbar, float(h.noise))
            return kept_rows(X, U, self.max_points, rule, candidates)

    # ------------------------------------------------------------------------------------------- properties
    @property
    def num_points(self) -> int:
        """Number k of transitions conditioned on."""
        return self.X_train.shape[0]

    @property
    def lengthscale(self) -> Tensor:
        """(n,) ARD lengthscales ℓ."""
        return self._conditioned.ell.clone()

    @property
    def A(self) -> Tensor:
        """(n, n) row covariance A."""
        return self._conditioned.A.clone()

    @property
    def Bbar(self) -> Tensor:
        """(1+m, 1+m) prior column covariance B̄."""
        return self._conditioned.Bbar.clone()

    @property
    def noise(self) -> float:
        """Observation noise σ² (noise covariance σ²A)."""
        return self._conditioned.noise

    outputscale: float = 1.0  # σ_f², fixed (identifiability)

    # ------------------------------------------------------------------------------------------ likelihood
    def log_marginal_likelihood(self) -> Tensor:
        """log p(Y) of the conditioned data at the current hyperparameters (a 0-d tensor)."""
        if self.num_points == 0:
            raise ArgumentError("log_marginal_likelihood needs data: call fit or condition first")
        with torch.no_grad():
            return self._log_marginal_likelihood(self.X_train, *self._targets(*self._data()))

    def _log_marginal_likelihood(self, X: Tensor, Ubar: Tensor, Y: Tensor) -> Tensor:
        """log p(Y) = log N(vec Y; 0, K ⊗ A), differentiable in the hyperparameters."""
        h = self.hyper
        return KroneckerLogLikelihood.apply(h.lengthscale, h.Bbar, h.noise, h.A, X, Ubar, Y)

    # ------------------------------------------------------------------------------------------ posterior
    def posterior(self, x: Tensor) -> Posterior:
        """M_k(x) (b, n, 1+m) and B_k(x, x) (b, 1+m, 1+m), (2.37)-(2.38), for states x (b, n)."""
        return self._conditioned.posterior(check_states(x, self.n, "x"))

    def prior_share(self, x: Tensor) -> Tensor:
        """tr B_k(x, x) / tr B̄ for states x (b, n) -> (b,): the share of the prior's column variance (2.38) the
        posterior keeps, near 0 at the data, 1 far from it, where M_k is the prior mean."""
        B = self.posterior(x).B
        return torch.diagonal(B, dim1=-2, dim2=-1).sum(-1) / torch.trace(self._conditioned.Bbar)

    def mean(self, x: Tensor) -> Tensor:
        """M_k(x) (b, n, 1+m) alone, without the covariance (model rollouts)."""
        return self._conditioned.mean(check_states(x, self.n, "x"))

    def cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        """B_k(x1_i, x2_j) = κ(x1_i, x2_j)B̄ − C(x1_i)ᵀK⁻¹C(x2_j), shape (q1, q2, 1+m, 1+m)."""
        return self._conditioned.cross_covariance(
            check_states(x1, self.n, "x1"), check_states(x2, self.n, "x2")
        )

    def jet(self, x: Tensor) -> Jet:
        """Posterior moments and their derivatives at x (b, n), DESIGN §2.3 (`ConditionedGP.jet`)."""
        return self._conditioned.jet(check_states(x, self.n, "x"))

    # ------------------------------------------------------------------------------------------ internals
    def _refresh(self) -> None:
        """Rebuild the conditioned posterior from the data and hyperparameters (the one place where it is)."""
        h = self.hyper
        with torch.no_grad():
            ell, A, Bbar, noise = h.lengthscale, h.A, h.Bbar, float(h.noise)
        X, U, Xdot = self._data()
        self._conditioned = ConditionedGP(
            X, *self._targets(X, U, Xdot), ell, A, Bbar, noise, self.prior_mean, self.chunk_elements
        )

    def _targets(self, X: Tensor, U: Tensor, Xdot: Tensor) -> tuple[Tensor, Tensor]:
        """Ū (k, 1+m) and Y = Ẋ − M0(X)ū row-wise (k, n)."""
        Ubar = torch.cat([torch.ones_like(U[:, :1]), U], dim=1)
        with torch.no_grad():
            M0 = prior_mean_at(self.prior_mean, X, self.n, 1 + self.m)
            Y = Xdot - (M0 @ Ubar[:, :, None]).squeeze(-1)
        return Ubar, Y

    def _data(self) -> tuple[Tensor, Tensor, Tensor]:
        return self.X_train, self.U_train, self.Xdot_train

    def _state(self) -> dict[str, Tensor]:
        return {key: value.detach().clone() for key, value in self.hyper.state_dict().items()}
