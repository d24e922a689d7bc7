"""An affine state-feedback policy for systems the thesis's RBF actor does not fit (beyond the thesis).

    μ(x) = clip(b + K(x − x_ref) [+ W φ(x)], low, high),   π(u|x) = N(μ(x), diag σ²),   σ = softplus(ρ) + min_std

with the gain K (m, n), the bias b (m,), the reference state x_ref (n,) and, optionally, RBF terms W φ(x) on the
thesis's features (`features`, Table 4.1's map) for what a linear law misses. The mean is clipped to the action
box, so the policy's own action is what the system applies (a loaded policy acts correctly on any simulator).

A balancing or hovering task is a regulation problem around an equilibrium, where a linear law is the natural
class (an LQR clipped to the force box solves the cart-pole task) and a 400-weight RBF mean is not: its random
features carry no notion of a restoring force, and a search over them starts far from any stabilising law.
Initialisation (``init``, at the first `initialise(model)`, i.e. the first policy search under the GP):
"lqr" sets b to the least-squares equilibrium input of the model's posterior mean at x_ref (f(x_ref) + Bb ≈ 0,
clipped to the box, B = M(x_ref)e_{1..m}), linearises the mean there, ẋ ≈ A(x − x_ref) + B(u − b) with A the
Jacobian of f(x) + G(x)b (the drift's and the input term's, `safelearn.lqr.input_jacobian`), and sets
K = −R⁻¹BᵀP from the continuous algebraic Riccati equation with weights Q = diag(``lqr_q``), R = ``lqr_r``·I;
where the ARE has no stabilising solution (an uncontrollable linearisation), or ``init="zero"``, K = 0 and b = the
box centre. The search then improves it under the chance constraint; the RBF terms start at zero.

Search interface (shared with `GaussianActor`, what `CMAPolicySearch` searches): θ = [vec K, b, vec W] (`theta`,
`set_theta`), and `population_mean(thetas (P, d), x (b, n), candidate (b,))` the mean of candidate c(i) at x_i.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.distributions import Normal

from safelearn.agents.features import DTYPE, RBFFeatures
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.lqr import equilibrium_input, input_jacobian, riccati
from safelearn.models.base import DynamicsModel
from safelearn.seeding import Streams

INITS = ("lqr", "zero")


class AffineActor(nn.Module):
    """Gaussian policy with the affine (+ optional RBF) mean of the module docstring.

    Args:
        reference: (n,) x_ref.
        low, high: (m,) the action box the mean is clipped to.
        features: the fitted, frozen feature map φ of the optional RBF terms (None: no RBF terms).
        init: "lqr" or "zero" (module docstring).
        lqr_q: (n,) the state weights of the LQR initialisation.
        lqr_r: the input weight of the LQR initialisation (> 0).
        std: the initial σ (> min_std).
        min_std: floor of σ (> 0).
    """

    def __init__(
        self,
        reference: Sequence[float],
        low: Sequence[float],
        high: Sequence[float],
        features: RBFFeatures | None = None,
        init: str = "lqr",
        lqr_q: Sequence[float] | None = None,
        lqr_r: float = 1.0,
        std: float = 0.3,
        min_std: float = 1e-5,
    ) -> None:
        super().__init__()
        ref = torch.as_tensor(np.asarray(reference, dtype=np.float64))
        lo, hi = (torch.as_tensor(np.asarray(v, dtype=np.float64)).reshape(-1) for v in (low, high))
        if ref.ndim != 1 or not torch.isfinite(ref).all():
            raise ArgumentError(f"reference must be a finite list of n numbers; got {reference!r}")
        if lo.shape != hi.shape or not (
            torch.isfinite(lo).all() and torch.isfinite(hi).all() and (lo < hi).all()
        ):
            raise ArgumentError(
                f"low/high must be a finite action box with low < high; got {low!r}, {high!r}"
            )
        if init not in INITS:
            raise ArgumentError(f"init={init!r}: allowed: {', '.join(INITS)}")
        if features is not None and (not isinstance(features, RBFFeatures) or not features.fitted):
            raise ArgumentError(f"features must be None or a fitted RBFFeatures; got {features!r}")
        if features is not None and features.n != ref.numel():
            raise ArgumentError(
                f"features are fitted on n={features.n} states; reference has n={ref.numel()}"
            )
        q = np.ones(ref.numel()) if lqr_q is None else np.asarray(lqr_q, dtype=np.float64)
        if q.shape != (ref.numel(),) or not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ArgumentError(f"lqr_q must be {ref.numel()} finite numbers >= 0; got {lqr_q!r}")
        if not (
            math.isfinite(lqr_r) and lqr_r > 0 and math.isfinite(min_std) and min_std > 0 and std > min_std
        ):
            raise ArgumentError(f"need lqr_r > 0 and std > min_std > 0; got {lqr_r!r}, {std!r}, {min_std!r}")
        self.n, self.m = ref.numel(), lo.numel()
        self.features, self.init, self.min_std = features, init, float(min_std)
        self.lqr_q, self.lqr_r = q, float(lqr_r)
        self.register_buffer("reference", ref.clone())
        self.register_buffer("low", lo.clone())
        self.register_buffer("high", hi.clone())
        self.register_buffer("initialised", torch.tensor(False))
        self.gain = nn.Parameter(torch.zeros(self.m, self.n, dtype=DTYPE))
        self.bias = nn.Parameter(0.5 * (lo + hi))
        self.std_raw = nn.Parameter(torch.full((self.m,), math.log(math.expm1(std - min_std)), dtype=DTYPE))
        d = 0 if features is None else features.n_components
        self.rbf = nn.Parameter(torch.zeros(self.m, d, dtype=DTYPE))

    # ---- the policy ---------------------------------------------------------------------------------------
    def _raw_mean(self, x: Tensor) -> Tensor:
        """b + K(x − x_ref) [+ W φ(x)], unclipped: (b, n) -> (b, m)."""
        mean = self.bias + (x - self.reference) @ self.gain.T
        return mean if self.features is None else mean + self.features(x) @ self.rbf.T

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """μ(x) (clipped to the box), σ: (b, n) -> (b, m), (b, m)."""
        x = torch.as_tensor(x, dtype=DTYPE)
        mean = torch.clamp(self._raw_mean(x), self.low, self.high)
        std = nn.functional.softplus(self.std_raw) + self.min_std
        return mean, std.expand_as(mean)

    def distribution(self, x: Tensor, phi: Tensor | None = None) -> Normal:
        """π(·|x) with batch shape (b, m)."""
        mean, std = self(x)
        return Normal(mean, std, validate_args=False)

    def sample(self, x: Tensor, generator: torch.Generator) -> Tensor:
        """u = μ(x) + σ·ε, ε ~ N(0, I) from `generator`: (b, n) -> (b, m), no gradient, not clipped."""
        with torch.no_grad():
            mean, std = self(x)
            return mean + std * torch.randn(mean.shape, generator=generator, dtype=DTYPE)

    def mean_action(self, x: Tensor) -> Tensor:
        """μ(x), inside the action box: (b, n) -> (b, m), no gradient."""
        with torch.no_grad():
            return self(x)[0]

    # ---- the search interface -----------------------------------------------------------------------------
    def theta(self) -> Tensor:
        """θ = [vec K, b, vec W]: (m(n + 1 + D),) float64."""
        return torch.cat(
            [self.gain.detach().reshape(-1), self.bias.detach(), self.rbf.detach().reshape(-1)]
        ).clone()

    def set_theta(self, theta: Tensor) -> None:
        """Write θ into K, b and W."""
        sizes = (self.gain.numel(), self.m, self.rbf.numel())
        if theta.shape != (sum(sizes),):
            raise ArgumentError(f"theta must have {sum(sizes)} entries; got shape {tuple(theta.shape)}")
        gain, bias, rbf = torch.split(theta.to(DTYPE), sizes)
        with torch.no_grad():
            self.gain.copy_(gain.reshape(self.gain.shape))
            self.bias.copy_(bias)
            self.rbf.copy_(rbf.reshape(self.rbf.shape))

    def population_mean(self, thetas: Tensor, x: Tensor, candidate: Tensor) -> Tensor:
        """The clipped mean of candidate θ_{c(i)} at x_i: thetas (P, d), x (b, n), candidate (b,) -> (b, m)."""
        P, nm = thetas.shape[0], self.gain.numel()
        K = thetas[:, :nm].reshape(P, self.m, self.n)[candidate]  # (b, m, n)
        b = thetas[:, nm : nm + self.m][candidate]  # (b, m)
        mean = b + torch.einsum("bmn,bn->bm", K, x - self.reference)
        if self.features is not None:
            W = thetas[:, nm + self.m :].reshape(P, self.m, -1)[candidate]  # (b, m, D)
            mean = mean + torch.einsum("bd,bmd->bm", self.features(x), W)
        return torch.clamp(mean, self.low, self.high)

    # ---- initialisation -----------------------------------------------------------------------------------
    @torch.no_grad()
    def initialise(self, model: DynamicsModel) -> dict[str, float]:
        """The ``init`` of the module docstring under ``model``, once (later calls leave the policy as it is);
        returns ``policy/init_lqr`` (1 if the LQR gain was set)."""
        if bool(self.initialised):
            return {}
        self.initialised.fill_(True)
        if self.init == "zero":
            return {"policy/init_lqr": 0.0}
        x = self.reference[None]
        jet = model.jet(x)
        M = jet.M[0].numpy()  # (n, 1+m)
        B = M[:, 1:]
        try:  # a linearisation that cannot be solved (non-finite, uncontrollable) leaves K = 0 and the centre
            u_eq = equilibrium_input(M, self.low.numpy(), self.high.numpy())
        except np.linalg.LinAlgError:
            return {"policy/init_lqr": 0.0}
        A = jet.J[0].numpy() + input_jacobian(model, self.reference, u_eq)  # ∂ẋ/∂x at (x_ref, u_eq)
        P = riccati(A, B, self.lqr_q, self.lqr_r)
        K = None if P is None else -(B.T @ P) / self.lqr_r
        if K is None or not np.all(np.isfinite(K)) or not np.all(np.isfinite(u_eq)):
            return {"policy/init_lqr": 0.0}
        self.gain.copy_(torch.as_tensor(K))
        self.bias.copy_(torch.as_tensor(u_eq))
        return {"policy/init_lqr": 1.0}


def affine_policy(
    env: ControlAffineEnv,
    streams: Streams,
    reference: Sequence[float],
    init: str = "lqr",
    lqr_q: Sequence[float] | None = None,
    lqr_r: float = 1.0,
    std: float = 0.3,
    min_std: float = 1e-5,
    rbf_features: int = 0,
    low: Sequence[float] | None = None,
    high: Sequence[float] | None = None,
    gammas: Sequence[float] = (5.0, 2.0, 1.0, 0.5),
    samples: int = 1000,
) -> AffineActor:
    """An `AffineActor` for a system: x_ref = ``reference``, the system's action box, and ``rbf_features`` RBF
    terms (0: none) on features fitted like the thesis's, on ``samples`` states uniform in [low, high]."""
    if len(reference) != env.n:
        raise ArgumentError(f"reference must have n={env.n} entries; got {list(reference)!r}")
    features = None
    if rbf_features:
        if low is None or high is None:
            raise ArgumentError("rbf_features > 0 needs the feature box low/high")
        states = streams.numpy("features").uniform(np.asarray(low), np.asarray(high), size=(samples, env.n))
        features = RBFFeatures(rbf_features, tuple(gammas), seed=streams.integer("features")).fit(states)
    return AffineActor(reference, env.action_low, env.action_high, features, init, lqr_q, lqr_r, std, min_std)
