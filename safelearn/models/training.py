"""Training of the matrix variate GP's hyperparameters: a MAP problem solved to convergence (DESIGN §2.1).

    θ* = argmax_θ J(θ),   J(θ) = [log p(Y | θ) + Σ log p(θ)] / (kn)

over the raw parameters of `Hyperparameters`, which are in units of the training data. The finite-difference
targets here are noise-free, so the likelihood alone has no finite optimum when σ² is free to shrink against
the signal: σ² falls to its floor while B̄ and ℓ grow together (the squared-exponential kernel tends to a
polynomial one that interpolates the data ever more confidently). With σ² the noise-to-signal ratio and a
floor on it (the noise constraint) the signal-to-noise ratio is bounded, and so are B̄ and ℓ; a lengthscale
prior keeps ℓ' finite also in a coordinate the data do not inform. The optimum is then a finite point.

Solver (`optimizer="lbfgs"`, the default): torch.optim.LBFGS with a strong Wolfe line search, stopped when the
largest gradient entry of J is below `tolerance_grad` or J or the step changes by less than
`tolerance_change`; `iterations` is only a safety cap. The floor is an inequality constraint, active on
noise-free data, which the constraint's transform reaches only as its raw parameter → −∞ (where L-BFGS
would crawl). So a σ² that starts on the floor (the data-based start, or a warm start from a fit that ended
there) is held there, an active constraint; if ∂J/∂σ² > 0 at the result (the KKT condition fails: the data
ask for more noise), training runs once more from the start with σ² = NOISE_START, free, and the better of
the two is kept. `optimizer="adam"` runs `iterations` Adam steps on all parameters instead (the old fixed
budget, kept for comparison: `benchmarks.gp_fit`).

Fail safe: a step to a non-finite J or a non-factorisable K ends training with the best iterate seen kept
(`TrainResult.stopped_early`); if J cannot be evaluated at the start, `maximise` raises LinAlgError and the
hyperparameters are unchanged.
"""

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from safelearn.models.hyperparameters import NOISE_START, Hyperparameters

OPTIMIZERS = ("lbfgs", "adam")


class Settings(NamedTuple):
    """How to solve the MAP problem: optimizer ("lbfgs" or "adam"), the iteration cap (L-BFGS) or budget
    (Adam), the learning rate (Adam) or initial step (L-BFGS), and L-BFGS's stopping tolerances."""

    optimizer: str = "lbfgs"
    iterations: int = 1000
    lr: float = 1.0
    tolerance_grad: float = 1e-5
    tolerance_change: float = 1e-9


class TrainResult(NamedTuple):
    """J at the start and at the returned hyperparameters, iterations and evaluations of J, the largest
    |∂J/∂θ_raw| at the returned hyperparameters (NaN without training), whether the solver stopped on its
    tolerances before the cap (L-BFGS only), and whether a failed step stopped it (best iterate kept)."""

    initial: float
    final: float
    iterations: int
    evaluations: int
    grad_norm: float
    converged: bool
    stopped_early: bool


class FitInfo(NamedTuple):
    """Outcome of `MatrixVariateGP.fit`: log p(Y) per datum (divided by kn) before and after training,
    optimiser iterations run, wall time (selection included), whether a non-finite or non-factorisable step
    stopped training early (the best iterate is kept), whether the fit failed (K not factorisable at the
    starting point: `fit` raised, the log-likelihoods are NaN and the model kept its previous state), whether
    L-BFGS stopped on its tolerances before the iteration cap, the evaluations of the objective, and the
    largest |∂J/∂θ_raw| of the per-datum objective J at the returned hyperparameters."""

    mll_initial: float
    mll_final: float
    iterations: int
    seconds: float
    stopped_early: bool
    failed: bool
    converged: bool = False
    evaluations: int = 0
    grad_norm: float = math.nan


class _Progress:
    """The best finite J seen and the hyperparameters that gave it; iterations and evaluations so far."""

    def __init__(self, hyper: Hyperparameters, value: float) -> None:
        self.hyper, self.value, self.state = hyper, value, _state(hyper)
        self.iterations, self.evaluations = 0, 0
        self.fresh = False  # the last evaluation was at the best iterate (its gradient is in .grad)

    def offer(self, value: float) -> None:
        self.evaluations += 1
        self.fresh = value > self.value
        if self.fresh:
            self.value, self.state = value, _state(self.hyper)

    def restore_best(self, evaluate: Callable[[], Tensor] | None = None) -> None:
        """Load the best iterate; with `evaluate`, also make .grad its gradient (evaluating only if needed)."""
        self.hyper.load_state_dict(self.state)
        if evaluate is not None and not self.fresh:
            evaluate()


def maximise(hyper: Hyperparameters, objective: Callable[[], Tensor], settings: Settings) -> TrainResult:
    """Maximise J = objective() (a 0-d tensor, differentiable in the parameters of `hyper`) in place.

    Raises:
        torch.linalg.LinAlgError: J is not finite or K not factorisable at the start (`hyper` unchanged).
    """
    with torch.no_grad():
        initial = _finite(objective())
    if settings.iterations == 0:
        return TrainResult(initial, initial, 0, 0, math.nan, False, False)
    progress = _Progress(hyper, initial)

    def evaluate() -> Tensor:
        """−J, with ∂(−J)/∂θ_raw in the .grad of every parameter of `hyper`."""
        hyper.zero_grad()
        value = objective()
        progress.offer(_finite(value))
        (-value).backward()
        return -value.detach()

    converged, stopped = False, False
    try:  # a non-finite or non-factorisable step ends training; the best hyperparameters seen are kept
        if settings.optimizer == "adam":
            _adam(hyper, evaluate, settings, progress)
        else:
            converged = _lbfgs_with_floor(hyper, evaluate, settings, progress)
    except torch.linalg.LinAlgError:
        stopped = True
    try:  # the gradient at the returned hyperparameters
        progress.restore_best(evaluate)
        grad_norm = _grad_norm(hyper)
    except torch.linalg.LinAlgError:
        grad_norm = math.nan
    progress.restore_best()
    return TrainResult(
        initial, progress.value, progress.iterations, progress.evaluations, grad_norm, converged, stopped
    )


def _lbfgs_with_floor(
    hyper: Hyperparameters, evaluate: Callable[[], Tensor], settings: Settings, progress: _Progress
) -> bool:
    """L-BFGS to convergence, σ² held on its floor if it starts there; if ∂J/∂σ² > 0 at the result (the KKT
    condition fails: the data ask for more noise), once more from the start with σ² = NOISE_START, free.
    Whether it converged before the iteration cap."""
    trained = [p for p in hyper.parameters() if p.requires_grad]
    start = _state(hyper)
    pinned = hyper.noise_at_floor() and hyper.raw_noise.requires_grad
    _lbfgs([p for p in trained if not (pinned and p is hyper.raw_noise)], evaluate, settings, progress)
    if progress.iterations >= settings.iterations:
        return False
    if not pinned:
        return True
    progress.restore_best(evaluate)
    (slope,) = torch.autograd.grad(hyper.noise, hyper.raw_noise)  # dσ²/dθ_raw > 0
    if float(hyper.raw_noise.grad * slope) >= 0:  # ∂(−J)/∂σ² >= 0: the floor is the constrained optimum
        return True
    hyper.load_state_dict(start)
    with torch.no_grad():
        noise = torch.tensor(max(NOISE_START, 2 * hyper.noise_floor), dtype=hyper.raw_noise.dtype)
        hyper.raw_noise.copy_(hyper.raw_noise_constraint.inverse_transform(noise))
    _lbfgs(trained, evaluate, settings, progress)
    return progress.iterations < settings.iterations


def _lbfgs(
    params: list[Tensor], evaluate: Callable[[], Tensor], settings: Settings, progress: _Progress
) -> None:
    """One torch.optim.LBFGS run (strong Wolfe) within the remaining iteration cap."""
    cap = settings.iterations - progress.iterations
    opt = torch.optim.LBFGS(
        params,
        lr=settings.lr,
        max_iter=cap,
        max_eval=4 * cap,  # the iteration cap binds first
        tolerance_grad=settings.tolerance_grad,
        tolerance_change=settings.tolerance_change,
        line_search_fn="strong_wolfe",
    )
    try:
        opt.step(evaluate)
    finally:
        progress.iterations += int(opt.state[params[0]].get("n_iter", 0))


def _adam(
    hyper: Hyperparameters, evaluate: Callable[[], Tensor], settings: Settings, progress: _Progress
) -> None:
    """`settings.iterations` Adam steps on every parameter."""
    opt = torch.optim.Adam([p for p in hyper.parameters() if p.requires_grad], lr=settings.lr)
    for _ in range(settings.iterations):
        opt.step(evaluate)
        progress.iterations += 1


def _finite(value: Tensor) -> float:
    """float(value), or LinAlgError if it is not finite."""
    out = float(value.detach())
    if not math.isfinite(out):
        raise torch.linalg.LinAlgError(f"the training objective is {out}")
    return out


def _grad_norm(hyper: Hyperparameters) -> float:
    """Largest |∂J/∂θ_raw| over the trained parameters (0 for one without a gradient)."""
    grads = [p.grad.abs().max() for p in hyper.parameters() if p.requires_grad and p.grad is not None]
    return float(torch.stack(grads).max()) if grads else math.nan


def _state(hyper: Hyperparameters) -> dict[str, Tensor]:
    return {key: value.detach().clone() for key, value in hyper.state_dict().items()}
