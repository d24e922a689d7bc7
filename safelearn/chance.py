"""The chance constraint of a run as one object, ``ChanceConstraint(p, zeta, bound)``, and (3.7) as a function of u.

    c⁽ʳ⁾(x, u) = κ·‖Lᵀū‖ + ζ − cᵀū,   admit (x, u)  ⇔  c⁽ʳ⁾(x, u) < 0                        (3.7)

with κ = √(p/(1−p)) (Cantelli, thesis (3.6)) or Φ⁻¹(p) (``bound="gaussian"``), (c, L) the cone form of
CBC⁽ʳ⁾ at x under a dynamics belief (`safelearn.safety.cbc_form`). Built once per run from the thesis knobs
and passed where (p, ζ, bound) would travel; the model and the barriers are given per call, since the belief
changes as the GP is refit. Fail safe as `safelearn.safety`: what cannot be computed is +inf (rejected).

Several barriers (a `BarrierSet` of J): the constraint holds **jointly**, P(CBC_j(x, u) > ζ for every j) >= p.
Each barrier gets the confidence p_J = 1 − (1 − p)/J (p itself for J = 1) and its own cone,

    c_j(x, u) = κ_J·‖L_jᵀū‖ + ζ − c_jᵀū,   κ_J = κ(p_J),      c(x, u) = max_j c_j(x, u) < 0,

so each cone bounds P(CBC_j <= ζ) by 1 − p_J (Cantelli, or the Gaussian quantile for r = 1), and Boole's
inequality bounds the probability that any barrier's condition fails by Σ_j (1 − p_J) = 1 − p. This needs no
assumption on how the J conditions depend on each other (they share the GP's F and are correlated). The joint c
is convex in u (a maximum of cones), so the filter's problem stays a second-order cone program, one cone per
barrier.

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
from typing import NamedTuple

import torch
from torch import Tensor

from safelearn.barriers import Barrier, BarrierSet, as_set
from safelearn.errors import ArgumentError
from safelearn.models.base import DynamicsModel
from safelearn.safety import (
    BOUNDS,
    CBCForm,
    SetForm,
    as_pair,
    broadcast,
    cbc_forms,
    confidence_factor,
    evaluate_form,
)

_CHUNK = 20_000  # states per cbc_forms call in `values` (bounds the (b, ·, k) buffers of a GP's jet)


class JointVerification(NamedTuple):
    """`ChanceConstraint.verify` of b state-action pairs against the J barriers of a set.

    Attributes:
        admit: (b,) bool, c(x, u) = max_j c_j(x, u) < 0 and finite.
        c: (b,) the joint constraint max_j c_j; +inf where any barrier's could not be computed.
        each: (b, J) c_j(x, u) of each barrier (with κ_J); +inf where not computable.
        mean: (b, J) E[CBC_j(x, u)]; NaN where not computable.
        var: (b, J) Var[CBC_j(x, u)]; NaN where not computable.
        n_failed: pairs rejected because something was non-finite or failed.
    """

    admit: Tensor
    c: Tensor
    each: Tensor
    mean: Tensor
    var: Tensor
    n_failed: int

    @property
    def binding(self) -> Tensor:
        """(b,) the index of the barrier with the largest c_j (the one that decides)."""
        return self.each.argmax(dim=-1)


def joint(each: Tensor) -> Tensor:
    """max_j c_j over the last axis: (..., J) -> (...) (the values themselves for J = 1)."""
    return each[..., 0] if each.shape[-1] == 1 else each.amax(dim=-1)


@dataclass(frozen=True)
class ChanceConstraint:
    """The chance constraint (3.7) with joint confidence p ∈ (0, 1), margin ζ >= 0 and a concentration bound.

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

    def p_each(self, J: int) -> float:
        """The confidence p_J = 1 − (1 − p)/J of each of J barriers (Boole's inequality; p for J = 1)."""
        if isinstance(J, bool) or not isinstance(J, int) or J < 1:
            raise ArgumentError(f"J={J!r}: the number of barriers must be an int >= 1")
        return self.p if J == 1 else 1.0 - (1.0 - self.p) / J

    def kappa(self, J: int = 1) -> float:
        """κ of (3.6)-(3.7) for each barrier of a set of J."""
        return confidence_factor(self.p_each(J), self.bound)

    def form(self, model: DynamicsModel, barriers: Barrier | BarrierSet, x: Tensor) -> SetForm:
        """The cone forms (c_j, L_j) of every barrier's CBC at the states x (b, n) under ``model``."""
        return cbc_forms(model, as_set(barriers), x)

    def function_each(self, form: SetForm) -> Callable[[Tensor], Tensor]:
        """u (b, m) -> c_j (b, J) at the states of ``form``, differentiable in u (+inf where not computable)."""
        J = form.c.shape[1]
        fns = [constraint_fn(form.barrier(j), self.p_each(J), self.zeta, self.bound) for j in range(J)]
        return lambda u: torch.stack([fn(u) for fn in fns], dim=-1)

    def function(self, form: SetForm) -> Callable[[Tensor], Tensor]:
        """u (b, m) -> c = max_j c_j (b,) at the states of ``form``, differentiable in u (+inf where not
        computable)."""
        each = self.function_each(form)
        return lambda u: joint(each(u))

    def evaluate(self, form: SetForm, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """mean (b, J), var (b, J) and c_j (b, J) of actions u (b, m) at the states of ``form`` (3.7), by the
        arithmetic of `safelearn.safety.verify`; NaN / NaN / +inf where not computable."""
        return evaluate_form(form, u, self.kappa(form.c.shape[1]), self.zeta)

    def verify(
        self, model: DynamicsModel, barriers: Barrier | BarrierSet, x: Tensor, u: Tensor
    ) -> JointVerification:
        """Admit iff c(x, u) = max_j c_j(x, u) < 0 (each finite). x (b, n) or (n,), u (b, m) or (m,); a single
        state is broadcast against many actions, a single action against many states."""
        x, u = as_pair(model, x, u)
        form, u = broadcast(self.form(model, barriers, x), u)
        mean, var, each = self.evaluate(form, u)
        c = joint(each)
        return JointVerification(c < 0, c, each, mean, var, int(torch.isinf(c).sum()))

    @torch.no_grad()
    def values_each(
        self, model: DynamicsModel, barriers: Barrier | BarrierSet, x: Tensor, u: Tensor
    ) -> Tensor:
        """c_j(x_i, u_i) for many pairs (x (N, n), u (N, m)) in chunks: (N, J), +inf where not computable."""
        barriers = as_set(barriers)
        out = [
            self.function_each(self.form(model, barriers, xs))(us)
            for xs, us in zip(torch.split(x, _CHUNK), torch.split(u, _CHUNK), strict=True)
        ]
        return torch.cat(out) if out else x.new_zeros(0, len(barriers))

    @torch.no_grad()
    def values(self, model: DynamicsModel, barriers: Barrier | BarrierSet, x: Tensor, u: Tensor) -> Tensor:
        """c(x_i, u_i) = max_j c_j for many pairs (x (N, n), u (N, m)) in chunks: (N,), +inf where not
        computable."""
        return joint(self.values_each(model, barriers, x, u))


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
