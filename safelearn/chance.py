"""The chance constraint of a run as one object, ``ChanceConstraint(p, zeta, bound)``, and (3.7) as a function of u.

    c⁽ʳ⁾(x, u) = κ·‖Lᵀū‖ + ζ − cᵀū,   admit (x, u)  ⇔  c⁽ʳ⁾(x, u) < 0                        (3.7)

with κ = √(p/(1−p)) (Cantelli, thesis (3.6)) or Φ⁻¹(p) (``bound="gaussian"``), (c, L) the cone form of
CBC⁽ʳ⁾ at x under a dynamics belief (`safelearn.safety.cbc_form`). Built once per run from the thesis knobs
and passed where (p, ζ, bound) would travel; the model and the barrier are given per call, since the belief
changes as the GP is refit. Fail safe as `safelearn.safety`: what cannot be computed is +inf (rejected).

`constraint_fn(form, p, zeta, bound)` is (3.7) at the fixed states of a form as a function of the actions,
differentiable in u. Its value equals :func:`safelearn.safety.chance_constraint`, but that function is not safely
differentiable: it takes √(‖Lᵀū‖²), whose gradient is NaN where Lᵀū = 0 (always under the oracle model, whose L
is 0), and its torch.where masking lets NaN rows of a failed form poison the gradient of the other rows. Here the
norm is torch.linalg.vector_norm (gradient 0 at 0) and failed rows are zeroed before any arithmetic, so the
gradient is finite everywhere and a failed pair (form not ok, or a non-finite action) is +inf with zero gradient,
exactly as `chance_constraint` fails safe. The actor-critic takes it for the pathwise gradient of its penalty.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from safelearn.barriers import Barrier
from safelearn.errors import ArgumentError
from safelearn.models.base import DynamicsModel
from safelearn.safety import BOUNDS, CBCForm, Verification, cbc_form, confidence_factor, verify

_CHUNK = 20_000  # states per cbc_form call in `values` (bounds the (b, ·, k) buffers of a GP's jet)


@dataclass(frozen=True)
class ChanceConstraint:
    """The chance constraint (3.7) with confidence p ∈ (0, 1), margin ζ >= 0 and a concentration bound.

    Raises:
        ArgumentError: p outside (0, 1), ζ negative or not finite, an unknown bound, or ``bound="gaussian"``
            with p <= 0.5 — one line naming the value and what is allowed.
    """

    p: float
    zeta: float
    bound: str = "cantelli"

    def __post_init__(self) -> None:
        if self.bound not in BOUNDS:
            raise ArgumentError(f"bound={self.bound!r}: allowed: {', '.join(BOUNDS)}")
        confidence_factor(self.p, self.bound)  # raises for p outside (0, 1), or <= 0.5 with gaussian
        if not (isinstance(self.zeta, int | float) and 0.0 <= self.zeta < float("inf")):
            raise ArgumentError(f"zeta={self.zeta!r}: must be a finite number >= 0")

    @property
    def kappa(self) -> float:
        """κ of (3.6)-(3.7)."""
        return confidence_factor(self.p, self.bound)

    def form(self, model: DynamicsModel, barrier: Barrier, x: Tensor) -> CBCForm:
        """The cone form (c, L) of CBC⁽ʳ⁾ at the states x (b, n) under ``model``."""
        return cbc_form(model, barrier, x)

    def function(self, form: CBCForm) -> Callable[[Tensor], Tensor]:
        """u (b, m) -> c⁽ʳ⁾ (b,) at the states of ``form``, differentiable in u (+inf where not computable)."""
        return constraint_fn(form, self.p, self.zeta, self.bound)

    def verify(self, model: DynamicsModel, barrier: Barrier, x: Tensor, u: Tensor) -> Verification:
        """Admit iff c⁽ʳ⁾(x, u) < 0 (`safelearn.safety.verify`)."""
        return verify(model, barrier, x, u, p=self.p, zeta=self.zeta, bound=self.bound)

    @torch.no_grad()
    def values(self, model: DynamicsModel, barrier: Barrier, x: Tensor, u: Tensor) -> Tensor:
        """c⁽ʳ⁾(x_i, u_i) for many pairs (x (N, n), u (N, m)) in chunks: (N,), +inf where not computable."""
        out = [
            self.function(self.form(model, barrier, xs))(us)
            for xs, us in zip(torch.split(x, _CHUNK), torch.split(u, _CHUNK), strict=True)
        ]
        return torch.cat(out) if out else x.new_zeros(0)


def constraint_fn(
    form: CBCForm, p: float, zeta: float, bound: str = "cantelli"
) -> Callable[[Tensor], Tensor]:
    """u (b, m) -> c⁽ʳ⁾(x_i, u_i) (b,) at the states of `form` (batch b, or 1 broadcast to the actions).

    Args:
        form: CBCForm of the fixed states (c (b, 1+m), L (b, 1+m, 1+m), ok (b,)).
        p: confidence level in (0, 1).
        zeta: margin ζ >= 0.
        bound: "cantelli" or "gaussian" (see :func:`safelearn.safety.confidence_factor`).

    Returns:
        A callable, differentiable in u, returning +inf (zero gradient) where the pair is not computable.
    """
    kappa = confidence_factor(p, bound)
    zeta = float(zeta)
    if not 0.0 <= zeta < float("inf"):
        raise ArgumentError(f"zeta must be a finite number >= 0; got {zeta!r}")
    if (
        form.c.ndim != 2
        or form.L.shape != (*form.c.shape, form.c.shape[-1])
        or form.ok.shape != form.c.shape[:1]
    ):
        raise ArgumentError(
            f"form must have c (b, 1+m), L (b, 1+m, 1+m), ok (b,); got c {tuple(form.c.shape)}, "
            f"L {tuple(form.L.shape)}, ok {tuple(form.ok.shape)}"
        )
    ok_form = form.ok & torch.isfinite(form.c).all(-1) & torch.isfinite(form.L).flatten(1).all(-1)  # (b,)
    c_form = torch.where(ok_form[:, None], form.c, torch.zeros_like(form.c))  # (b, 1+m)
    L = torch.where(ok_form[:, None, None], form.L, torch.zeros_like(form.L))  # (b, 1+m, 1+m)
    m = form.c.shape[-1] - 1

    def constraint(u: Tensor) -> Tensor:
        if u.ndim != 2 or u.shape[1] != m or (u.shape[0] != c_form.shape[0] and c_form.shape[0] != 1):
            raise ArgumentError(
                f"u must have shape (b={c_form.shape[0]}, m={m}) (any b for a form of batch 1); "
                f"got {tuple(u.shape)}"
            )
        ok = ok_form & torch.isfinite(u).all(-1)  # (b,)
        u_safe = torch.where(ok[:, None], u, torch.zeros_like(u))
        ubar = torch.cat([torch.ones_like(u_safe[:, :1]), u_safe], dim=1)  # (b, 1+m)
        mean = (c_form * ubar).sum(-1)  # E[CBC] = cᵀū
        std = torch.linalg.vector_norm((L.mT @ ubar[:, :, None]).squeeze(-1), dim=-1)  # ‖Lᵀū‖
        value = kappa * std + zeta - mean  # (3.7)
        return torch.where(ok, value, torch.full_like(value, float("inf")))

    return constraint
