"""Control barrier functions h(x), their derivatives, and the exact control barrier condition.

A barrier h: Rⁿ -> R encodes the safe set C = {x | h(x) >= 0} (2.16). For a control-affine system
ẋ = f(x) + g(x)u of relative degree r with respect to h, the exponential CBF condition of order r is
(Definition 4, (2.20)-(2.23))

    CBC⁽ʳ⁾(x, u) = L_f^r h(x) + L_g L_f^{r-1} h(x) u + k_alphaᵀ η(x),   η = [h, L_f h, ..., L_f^{r-1} h],

and k_alpha = (k_1, ..., k_r) must make s^r + k_r s^{r-1} + ... + k_1 Hurwitz so that h decays no faster than
the stable linear system (2.24) allows. `true_cbc` evaluates CBC⁽ʳ⁾ exactly (automatic differentiation) from
the true f and g; it is the oracle the probabilistic CBC of `safelearn.safety` is tested against.
`ecbf_invariant` tells whether states lie in the set from which CBC⁽ʳ⁾ >= 0 guarantees h >= 0 for all time
(for r = 2 that is smaller than C = {h >= 0}).

Shapes: states x (b, n), actions u (b, m); h (b,), ∇h (b, n), ∇²h (b, n, n).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from typing import NamedTuple, Self

import numpy as np
import torch
from torch import Tensor
from torch.func import grad, vmap

from safelearn.errors import ArgumentError

__all__ = [
    "AngularSectorBarrier",
    "Barrier",
    "HalfSpaceBarrier",
    "InvariantCheck",
    "check_k_alpha",
    "ecbf_invariant",
    "ecbf_poles",
    "true_cbc",
]


def _routh_first_column(coefficients: np.ndarray) -> np.ndarray:
    """First column of the Routh array of a0 s^d + a1 s^{d-1} + ... + ad (a0 > 0).

    The polynomial is Hurwitz iff every entry is > 0 (Routh-Hurwitz). A non-positive pivot stops the
    recursion (the polynomial is then not Hurwitz) and is returned as the last entry.
    """
    degree = len(coefficients) - 1
    width = degree // 2 + 1
    rows = [np.zeros(width), np.zeros(width)]
    rows[0][: len(coefficients[0::2])] = coefficients[0::2]
    rows[1][: len(coefficients[1::2])] = coefficients[1::2]
    column = [rows[0][0], rows[1][0]]
    for _ in range(2, degree + 1):
        above, pivot_row = rows[-2], rows[-1]
        if pivot_row[0] <= 0.0:
            break
        new = np.zeros(width)
        new[:-1] = (pivot_row[0] * above[1:] - above[0] * pivot_row[1:]) / pivot_row[0]
        rows.append(new)
        column.append(new[0])
    return np.asarray(column[: degree + 1])


def check_k_alpha(k_alpha: Sequence[float] | Tensor | np.ndarray, relative_degree: int | None = None) -> None:
    """Check the ECBF gains k_alpha = (k_1, ..., k_r) (Definition 4, (2.24)).

    k_alpha is valid iff s^r + k_r s^{r-1} + ... + k_1 is Hurwitz (every root has a negative real part),
    i.e. the closed loop η̇ = (𝔉 - 𝔊k_alphaᵀ)η of (2.21)-(2.22) is exponentially stable. Tested exactly with
    the Routh-Hurwitz criterion, so marginal gains such as (1, 0) (roots ±i) are rejected.

    Args:
        k_alpha: (r,) gains; k_1 multiplies h, k_r multiplies L_f^{r-1} h.
        relative_degree: if given, the required length r.

    Raises:
        ArgumentError: wrong shape or length, non-finite entries, or a non-Hurwitz polynomial.
    """
    k = np.asarray(k_alpha.detach().cpu() if isinstance(k_alpha, Tensor) else k_alpha, dtype=np.float64)
    if k.ndim != 1 or k.size == 0:
        raise ArgumentError(f"k_alpha must be a non-empty 1-D sequence, got shape {k.shape} ({k_alpha!r})")
    if relative_degree is not None and k.size != relative_degree:
        raise ArgumentError(
            f"k_alpha={k.tolist()} has length {k.size}, but relative_degree={relative_degree} needs exactly "
            f"{relative_degree} gains"
        )
    if not np.all(np.isfinite(k)):
        raise ArgumentError(f"k_alpha={k.tolist()} must be finite")
    coefficients = np.concatenate(([1.0], k[::-1]))  # s^r + k_r s^{r-1} + ... + k_1
    if not np.all(_routh_first_column(coefficients) > 0.0):
        roots = np.roots(coefficients)
        raise ArgumentError(
            f"k_alpha={k.tolist()} is not Hurwitz: s^{k.size} + k_r s^(r-1) + ... + k_1 has roots "
            f"{np.round(roots, 6).tolist()}; all real parts must be < 0 (e.g. k_alpha=(1, 2) for r=2)"
        )


class Barrier:
    """Thin base class of a control barrier function h with C = {x | h(x) >= 0} (2.16).

    Subclasses implement `h`, `grad` and `hess` analytically on batches; `relative_degree` r and the ECBF
    gains `k_alpha` (r,) float64 (multiplying η = [h, L_f h, ..., L_f^{r-1} h]) are validated here.

    Args:
        k_alpha: (r,) Hurwitz gains, see `check_k_alpha`.
        relative_degree: r >= 1, the order of the first time derivative of h in which u appears.
    """

    relative_degree: int
    k_alpha: Tensor

    def __init__(self, k_alpha: Sequence[float] | Tensor, relative_degree: int) -> None:
        if isinstance(relative_degree, bool) or not isinstance(relative_degree, int) or relative_degree < 1:
            raise ArgumentError(f"relative_degree must be an integer >= 1, got {relative_degree!r}")
        check_k_alpha(k_alpha, relative_degree)
        self.relative_degree = relative_degree
        self.k_alpha = torch.as_tensor(
            np.asarray(k_alpha.detach().cpu() if isinstance(k_alpha, Tensor) else k_alpha, dtype=np.float64)
        )

    def with_gains(self, k_alpha: Sequence[float] | Tensor) -> Self:
        """The same h with other ECBF gains (validated): e.g. slower poles for a safety filter whose actuator
        cannot brake within the few steps the system's own gains allow."""
        other = copy.copy(self)
        Barrier.__init__(other, k_alpha, self.relative_degree)
        return other

    def h(self, x: Tensor) -> Tensor:
        """Barrier value h(x): (b, n) -> (b,)."""
        raise NotImplementedError

    def grad(self, x: Tensor) -> Tensor:
        """Gradient ∇h(x): (b, n) -> (b, n)."""
        raise NotImplementedError

    def hess(self, x: Tensor) -> Tensor:
        """Hessian ∇²h(x): (b, n) -> (b, n, n)."""
        raise NotImplementedError

    def is_safe(self, x: Tensor) -> Tensor:
        """Membership of the safe set (2.16), h(x) >= 0: (b, n) -> (b,) bool."""
        return self.h(x) >= 0.0

    @staticmethod
    def _check_states(x: Tensor, min_dim: int) -> None:
        if not isinstance(x, Tensor) or x.ndim != 2 or x.shape[-1] < min_dim:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ArgumentError(f"x must be a (batch, n) tensor with n >= {min_dim}, got {shape}")


class HalfSpaceBarrier(Barrier):
    """Half-space barrier h(x) = normalᵀx - offset (4.2).

    Mountain Car: normal = (1, 0), offset = x_1,unsafe = -0.8, so h = x_1 + 0.8 and C = {x_1 >= -0.8}.
    ∇h = normal, ∇²h = 0.

    Args:
        normal: (n,) non-zero normal vector.
        offset: scalar offset.
        k_alpha: (r,) Hurwitz ECBF gains.
        relative_degree: r (2 for position constraints of second-order systems).
    """

    def __init__(
        self,
        normal: Sequence[float],
        offset: float,
        k_alpha: Sequence[float],
        relative_degree: int = 2,
    ) -> None:
        super().__init__(k_alpha, relative_degree)
        normal_array = np.asarray(normal, dtype=np.float64)
        if normal_array.ndim != 1 or normal_array.size == 0 or not np.all(np.isfinite(normal_array)):
            raise ArgumentError(f"normal must be a finite, non-empty 1-D sequence, got {normal!r}")
        if not np.any(normal_array != 0.0):
            raise ArgumentError(f"normal must not be the zero vector, got {normal!r}")
        if not math.isfinite(offset):
            raise ArgumentError(f"offset must be finite, got {offset!r}")
        self.normal = torch.as_tensor(normal_array)
        self.offset = float(offset)

    def h(self, x: Tensor) -> Tensor:
        self._check_dim(x)
        return x @ self.normal.to(x) - self.offset

    def grad(self, x: Tensor) -> Tensor:
        self._check_dim(x)
        return self.normal.to(x).expand(x.shape)

    def hess(self, x: Tensor) -> Tensor:
        self._check_dim(x)
        return x.new_zeros(*x.shape, x.shape[-1])

    def _check_dim(self, x: Tensor) -> None:
        n = self.normal.shape[0]
        self._check_states(x, n)
        if x.shape[-1] != n:
            raise ArgumentError(f"x must have n={n} columns to match normal, got shape {tuple(x.shape)}")


class AngularSectorBarrier(Barrier):
    """Angular sector barrier h(x) = cos(half_width) - cos(x[index] - center) (4.5).

    The unsafe set is the sector |x[index] - center| < half_width (mod 2π). Pendulum: index 0 (θ),
    center θ_unsafe = π/4, half_width Δθ = π/8. With s = sin(x[index] - center), c = cos(x[index] - center):
    ∇h = s·e_index, ∇²h = c·e_index e_indexᵀ.

    Args:
        index: state coordinate holding the angle.
        center: centre of the unsafe sector (rad).
        half_width: half-width of the unsafe sector, in (0, π) (rad).
        k_alpha: (r,) Hurwitz ECBF gains.
        relative_degree: r (2 for an angle of a second-order system).
    """

    def __init__(
        self,
        index: int,
        center: float,
        half_width: float,
        k_alpha: Sequence[float],
        relative_degree: int = 2,
    ) -> None:
        super().__init__(k_alpha, relative_degree)
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ArgumentError(f"index must be a non-negative integer, got {index!r}")
        if not math.isfinite(center):
            raise ArgumentError(f"center must be finite, got {center!r}")
        if not 0.0 < half_width < math.pi:
            raise ArgumentError(f"half_width must lie in (0, pi), got {half_width!r}")
        self.index = index
        self.center = float(center)
        self.half_width = float(half_width)

    def h(self, x: Tensor) -> Tensor:
        self._check_states(x, self.index + 1)
        return math.cos(self.half_width) - torch.cos(x[:, self.index] - self.center)

    def grad(self, x: Tensor) -> Tensor:
        self._check_states(x, self.index + 1)
        out = torch.zeros_like(x)
        out[:, self.index] = torch.sin(x[:, self.index] - self.center)
        return out

    def hess(self, x: Tensor) -> Tensor:
        self._check_states(x, self.index + 1)
        out = x.new_zeros(*x.shape, x.shape[-1])
        out[:, self.index, self.index] = torch.cos(x[:, self.index] - self.center)
        return out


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

    def h_single(x1: Tensor) -> Tensor:
        return barrier.h(x1.unsqueeze(0)).squeeze(0)

    def lf_h_single(x1: Tensor) -> Tensor:
        return torch.dot(grad(h_single)(x1), drift(x1.unsqueeze(0)).squeeze(0))

    f = drift(x)  # (b, n)
    g = gain(x)  # (b, n, m)
    if g.ndim != 3 or g.shape[:2] != x.shape or g.shape[2] != u.shape[1]:
        raise ArgumentError(f"gain(x) must be (batch, n, m) = {(*x.shape, u.shape[1])}, got {tuple(g.shape)}")
    xdot = f + (g @ u.unsqueeze(-1)).squeeze(-1)  # (b, n)
    h = barrier.h(x)
    a = vmap(grad(h_single))(x)  # (b, n)
    if r == 1:
        return (a * xdot).sum(-1) + k[0] * h
    lg_h = (a.unsqueeze(-1) * g).sum(-2)  # (b, m)
    scale = 1.0 + a.norm(dim=-1, keepdim=True) * g.norm(dim=-2)
    if torch.any(lg_h.abs() > 1e-9 * scale):
        raise ArgumentError(
            f"barrier declares relative_degree=2 but L_g h = {lg_h.detach().flatten()[:4].tolist()} != 0; "
            "use relative_degree=1 for this barrier and system"
        )
    p = vmap(grad(lf_h_single))(x)  # ∇(L_f h), (b, n)
    lf_h = (a * f).sum(-1)
    return (p * xdot).sum(-1) + k[0] * h + k[1] * lf_h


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
