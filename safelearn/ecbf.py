"""The exact control barrier condition of the true system, and the invariant set of the exponential CBF.

`true_cbc` evaluates CBC⁽ʳ⁾ (Definition 4, (2.18)) exactly, by automatic differentiation, from the true f and g;
it is the oracle the probabilistic CBC of `safelearn.safety` is tested against. `ecbf_invariant` tells whether
states lie in the set from which CBC⁽ʳ⁾ >= 0 guarantees h >= 0 for all time (for r = 2 that is smaller than
C = {h >= 0}).

Shapes: states x (b, n), actions u (b, m); f (b, n), g (b, n, m).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor
from torch.func import grad, vmap

from safelearn.barriers import Barrier
from safelearn.errors import ArgumentError

__all__ = ["InvariantCheck", "control_term", "ecbf_invariant", "ecbf_poles", "true_cbc"]


def true_cbc(
    barrier: Barrier,
    drift: Callable[[Tensor], Tensor],
    gain: Callable[[Tensor], Tensor],
    x: Tensor,
    u: Tensor,
) -> Tensor:
    """Exact control barrier condition CBC⁽ʳ⁾(x, u) of the true system (2.18), Definition 4.

    r = 1:  CBC⁽¹⁾ = ∇hᵀ(f + g u) + k_1 h.
    r = 2:  CBC⁽²⁾ = ∇(L_f h)ᵀ(f + g u) + k_1 h + k_2 L_f h,  L_f h = ∇hᵀf,
            i.e. L_f² h + L_g L_f h u + k_alphaᵀη (DESIGN §2.3 with the true F); requires L_g h = 0.

    All derivatives of h and f come from torch.func (per-sample grad under vmap) through `barrier.h` and
    `drift`, so the result is exact up to rounding and independent of `barrier.grad`/`barrier.hess`.

    Args:
        barrier: the barrier; its relative_degree selects r and its k_alpha the gains.
        drift: f, (b, n) -> (b, n), torch-differentiable and vmap-compatible, row-wise.
        gain: g, (b, n) -> (b, n, m).
        x: (b, n) states.
        u: (b, m) actions.

    Returns:
        (b,) CBC⁽ʳ⁾(x, u).

    Raises:
        NotImplementedError: relative degree other than 1 or 2.
        ArgumentError: bad shapes, or r = 2 while L_g h(x) != 0 (h is then of relative degree 1 at x).
    """
    r = barrier.relative_degree
    if r not in (1, 2):
        raise NotImplementedError(f"true_cbc supports relative degree r = 1 or 2, got r = {r}")
    if x.ndim != 2 or u.ndim != 2 or x.shape[0] != u.shape[0]:
        raise ArgumentError(
            f"x must be (batch, n) and u (batch, m) with the same batch, "
            f"got {tuple(x.shape)} and {tuple(u.shape)}"
        )
    k = barrier.k_alpha.to(x)
    f = drift(x)  # (b, n)
    g = gain(x)  # (b, n, m)
    if g.ndim != 3 or g.shape[:2] != x.shape or g.shape[2] != u.shape[1]:
        raise ArgumentError(f"gain(x) must be (batch, n, m) = {(*x.shape, u.shape[1])}, got {tuple(g.shape)}")
    xdot = f + (g @ u.unsqueeze(-1)).squeeze(-1)  # (b, n)
    h = barrier.h(x)
    a = vmap(grad(_h_single(barrier)))(x)  # (b, n)
    if r == 1:
        return (a * xdot).sum(-1) + k[0] * h
    lg_h = (a.unsqueeze(-1) * g).sum(-2)  # (b, m)
    scale = 1.0 + a.norm(dim=-1, keepdim=True) * g.norm(dim=-2)
    if torch.any(lg_h.abs() > 1e-9 * scale):
        raise ArgumentError(
            f"barrier declares relative_degree=2 but L_g h = {lg_h.detach().flatten()[:4].tolist()} != 0; "
            "use relative_degree=1 for this barrier and system"
        )
    p = vmap(grad(_lf_h_single(barrier, drift)))(x)  # ∇(L_f h), (b, n)
    lf_h = (a * f).sum(-1)
    return (p * xdot).sum(-1) + k[0] * h + k[1] * lf_h


def control_term(
    barrier: Barrier, drift: Callable[[Tensor], Tensor], gain: Callable[[Tensor], Tensor], x: Tensor
) -> Tensor:
    """The control term L_g L_f^{r-1} h(x) of CBC⁽ʳ⁾ (the factor of u in (2.18)): (b, n) -> (b, m).

    r = 1: ∇hᵀg;  r = 2: ∇(L_f h)ᵀg. Where it vanishes the action has no authority over the barrier's condition:
    the CBF-QP cannot repair an action there, and the condition is met or broken by the state alone (a quadratic
    track barrier h = x_max² − p² at p = 0, say). By automatic differentiation, as `true_cbc`.
    """
    r = barrier.relative_degree
    if r not in (1, 2):
        raise NotImplementedError(f"control_term supports relative degree r = 1 or 2, got r = {r}")
    g = gain(x)  # (b, n, m)
    a = vmap(grad(_h_single(barrier)))(x) if r == 1 else vmap(grad(_lf_h_single(barrier, drift)))(x)
    return (a.unsqueeze(-1) * g).sum(-2)


class Authority(NamedTuple):
    """Where a barrier's control term vanishes on a grid of states, see `vanishing_control_term`.

    Attributes:
        state: (n,) the grid state with the smallest |L_g L_f^{r-1} h|.
        size: that smallest |L_g L_f^{r-1} h|.
        input: None where the term vanishes at a grid state; else the input (0-based) whose entry changes sign
            over the grid (the others acting nowhere on it), so that the term vanishes between grid states.
    """

    state: Tensor
    size: float
    input: int | None


def vanishing_control_term(
    barrier: Barrier, drift: Callable[[Tensor], Tensor], gain: Callable[[Tensor], Tensor], grid: Tensor
) -> Authority | None:
    """Whether the control term L_g L_f^{r-1} h (`control_term`) vanishes on a grid over a box (b, n), or between
    its states: there no action can repair the barrier's condition. None where the input acts everywhere.

    Between states: the inputs whose entry is zero on the whole grid are set aside; if one input is left and its
    entry takes both signs, it vanishes in the (connected) box, by the intermediate value theorem. So the wall
    y ≤ 1 of a unicycle, ∇hᵀg = (−v sin θ, 0), is found on θ ∈ [−0.5, 0.4], whose grid misses θ = 0.
    """
    term = control_term(barrier, drift, gain, grid)  # (b, m)
    size = term.norm(dim=-1)
    tol = 1e-9 * max(float(size.max()) if size.numel() else 0.0, 1e-300)
    acts = (term.abs() > tol).any(dim=0)  # (m,) the inputs that act somewhere on the grid
    acting = term[:, acts]
    i = int(torch.argmin(size)) if size.numel() else 0
    if bool((size <= tol).any()):
        return Authority(grid[i], float(size[i]), None)
    if acting.shape[1] == 1 and bool((acting < 0).any()) and bool((acting > 0).any()):
        return Authority(grid[i], float(size[i]), int(acts.nonzero()[0]))
    return None


def authority_text(found: Authority) -> str:
    """Where it vanishes, for a message: "smallest |L_g L_f^(r-1) h| = 0 at [..]" or, between grid states, "its
    entry for u1 changes sign in the box; smallest |L_g L_f^(r-1) h| on the grid 0.025 at [..]"."""
    x = "[" + ", ".join(f"{v:.4g}" for v in found.state.tolist()) + "]"
    if found.input is None:
        return f"smallest |L_g L_f^(r-1) h| = 0 at {x}"
    return (
        f"its entry for u{found.input + 1} changes sign in the box; smallest |L_g L_f^(r-1) h| on the grid "
        f"{found.size:.3g} at {x}"
    )


def _h_single(barrier: Barrier) -> Callable[[Tensor], Tensor]:
    """h of one state (n,) -> (), for torch.func."""
    return lambda x1: barrier.h(x1.unsqueeze(0)).squeeze(0)


def _lf_h_single(barrier: Barrier, drift: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    """L_f h = ∇hᵀf of one state (n,) -> (), for torch.func."""
    h_single = _h_single(barrier)
    return lambda x1: torch.dot(grad(h_single)(x1), drift(x1.unsqueeze(0)).squeeze(0))


class InvariantCheck(NamedTuple):
    """Membership of the ECBF invariant set, see `ecbf_invariant`.

    Attributes:
        inside: (b,) bool, all margins >= 0 (False for NaN margins and, with complex poles, for every state).
        margins: (b, r) ν_0 = h and, for r = 2, ν_1 = L_f h + p_1 h.
        poles: (r,) float64, p_1 (the larger) and p_2 with s^r + k_r s^{r-1} + ... + k_1 = ∏(s + p_i);
            for complex poles both entries are their real part k_2/2.
        real_poles: whether the poles are real (always for r = 1).
    """

    inside: Tensor
    margins: Tensor
    poles: Tensor
    real_poles: bool


def ecbf_poles(k_alpha: Tensor) -> tuple[Tensor, bool]:
    """Poles p_i > 0 of s^r + ... + k_1 = ∏(s + p_i) for r = 1, 2, larger first: ((r,), real).

    r = 1: p_1 = k_1. r = 2: p = (k_2 ± sqrt(k_2² - 4k_1))/2; for k_2² < 4k_1 (complex) both are k_2/2.
    """
    k = k_alpha.to(torch.float64)
    if k.numel() == 1:
        return k.clone(), True
    if k.numel() != 2:
        raise NotImplementedError(f"ecbf_poles supports relative degree r = 1 or 2, got r = {k.numel()}")
    k1, k2 = float(k[0]), float(k[1])
    discriminant = k2 * k2 - 4.0 * k1
    if discriminant < 0.0:
        return torch.tensor([k2 / 2, k2 / 2], dtype=torch.float64), False
    root = math.sqrt(discriminant)
    return torch.tensor([(k2 + root) / 2, (k2 - root) / 2], dtype=torch.float64), True


def ecbf_invariant(barrier: Barrier, drift: Callable[[Tensor], Tensor], x: Tensor) -> InvariantCheck:
    """Whether x lies in the invariant set of the exponential CBF condition (2.24), with margins.

    r = 1: CBC⁽¹⁾ = ḣ + k_1 h >= 0 gives h(t) >= e^{-k_1 t} h(0), so the set is {h >= 0}.
    r = 2 (L_g h = 0, so ḣ = L_f h of the true drift, g does not enter): write
    s² + k_2 s + k_1 = (s + p_1)(s + p_2) and ν_1 = ḣ + p_1 h. Then ν̇_1 + p_2 ν_1 = ḧ + k_2 ḣ + k_1 h =
    CBC⁽²⁾ >= 0, so ν_1(t) >= e^{-p_2 t} ν_1(0), and ḣ + p_1 h = ν_1 >= 0 gives h(t) >= e^{-p_1 t} h(0)
    (comparison lemma, Nguyen & Sreenath 2016). The set is {h >= 0 and L_f h + p_1 h >= 0}: the thesis's
    "whenever h(x_0) >= 0" under (2.24) is not enough, a state with h >= 0 moving fast towards the boundary
    can leave C even if CBC⁽²⁾ >= 0 is enforced exactly. Either order of real poles gives an invariant
    set; p_1 = the larger root gives the larger one (for h >= 0, ḣ + p_2 h >= 0 implies ḣ + p_1 h >= 0),
    and it is exactly the set from which the worst case ḧ = -k_2 ḣ - k_1 h keeps h >= 0.
    Complex poles σ ± iω (k_2² < 4k_1): the worst case e^{-σt}(a cos ωt + b sin ωt) crosses h < 0 from
    every state but the origin, so no state is certified: `inside` is all False (margins use p_1 = σ,
    for information only).
    The guarantee is for continuous time and assumes an admissible u with CBC⁽ʳ⁾ >= 0 exists along the way.

    Args:
        barrier: the barrier (relative_degree 1 or 2, its k_alpha).
        drift: the true f, (b, n) -> (b, n).
        x: (b, n) states.

    Returns:
        InvariantCheck with (b,) inside, (b, r) margins [h, L_f h + p_1 h], the poles and real_poles.

    Raises:
        NotImplementedError: relative degree other than 1 or 2.
        ArgumentError: x not a (batch, n) tensor, or drift(x) of another shape.
    """
    r = barrier.relative_degree
    if r not in (1, 2):
        raise NotImplementedError(f"ecbf_invariant supports relative degree r = 1 or 2, got r = {r}")
    if not isinstance(x, Tensor) or x.ndim != 2:
        shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
        raise ArgumentError(f"x must be a (batch, n) tensor, got {shape}")
    poles, real = ecbf_poles(barrier.k_alpha)
    h = barrier.h(x)  # (b,)
    if r == 1:
        margins = h.unsqueeze(-1)
    else:
        f = drift(x)
        if f.shape != x.shape:
            raise ArgumentError(f"drift(x) must have the shape of x {tuple(x.shape)}, got {tuple(f.shape)}")
        lf_h = (barrier.grad(x) * f).sum(-1)  # ḣ = L_f h, (b,)
        margins = torch.stack((h, lf_h + float(poles[0]) * h), dim=-1)  # (b, 2)
    inside = (margins >= 0.0).all(dim=-1)
    if not real:
        inside = torch.zeros_like(inside)
    return InvariantCheck(inside, margins, poles, real)
