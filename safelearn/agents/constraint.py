"""The chance constraint (3.7) as a function of the actions at fixed states, differentiable in u.

    c⁽ʳ⁾(x_i, u) = κ·‖L_iᵀū‖ + ζ − c_iᵀū,   ū = [1; u]                                            (3.7)

for a :class:`~safelearn.safety.CBCForm` (c, L) built once at the states x_i. The value equals
:func:`safelearn.safety.chance_constraint`, but that function is not safely differentiable: it takes
√(‖Lᵀū‖²), whose gradient is NaN where Lᵀū = 0 (always under the oracle model, whose L is 0), and its
torch.where masking lets NaN rows of a failed form poison the gradient of the other rows. Here the norm is
torch.linalg.vector_norm (gradient 0 at 0) and failed rows are zeroed before any arithmetic, so the gradient
is finite everywhere and a failed pair (form not ok, or a non-finite action) is +inf with zero gradient,
exactly as `chance_constraint` fails safe.

This is what :class:`~safelearn.agents.actor_critic.ActorCritic` takes as its `constraint` for the
pathwise (reparameterised) gradient of the penalty through the action.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from safelearn.safety import CBCForm, confidence_factor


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
        raise ValueError(f"zeta must be a finite number >= 0; got {zeta!r}")
    if (
        form.c.ndim != 2
        or form.L.shape != (*form.c.shape, form.c.shape[-1])
        or form.ok.shape != form.c.shape[:1]
    ):
        raise ValueError(
            f"form must have c (b, 1+m), L (b, 1+m, 1+m), ok (b,); got c {tuple(form.c.shape)}, "
            f"L {tuple(form.L.shape)}, ok {tuple(form.ok.shape)}"
        )
    ok_form = form.ok & torch.isfinite(form.c).all(-1) & torch.isfinite(form.L).flatten(1).all(-1)  # (b,)
    c_form = torch.where(ok_form[:, None], form.c, torch.zeros_like(form.c))  # (b, 1+m)
    L = torch.where(ok_form[:, None, None], form.L, torch.zeros_like(form.L))  # (b, 1+m, 1+m)
    m = form.c.shape[-1] - 1

    def constraint(u: Tensor) -> Tensor:
        if u.ndim != 2 or u.shape[1] != m or (u.shape[0] != c_form.shape[0] and c_form.shape[0] != 1):
            raise ValueError(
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
