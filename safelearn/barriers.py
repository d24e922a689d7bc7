"""Control barrier functions h(x), their derivatives, and the exact control barrier condition.

A barrier h: Rⁿ -> R encodes the safe set C = {x | h(x) >= 0} (2.16). For a control-affine system
ẋ = f(x) + g(x)u of relative degree r with respect to h, the exponential CBF condition of order r is
(Definition 4, (2.20)-(2.23))

    CBC⁽ʳ⁾(x, u) = L_f^r h(x) + L_g L_f^{r-1} h(x) u + k_alphaᵀ η(x),   η = [h, L_f h, ..., L_f^{r-1} h],

and k_alpha = (k_1, ..., k_r) must make s^r + k_r s^{r-1} + ... + k_1 Hurwitz so that h decays no faster than
the stable linear system (2.24) allows (`check_k_alpha`). The exact CBC of the true system and the ECBF's
invariant set are in `safelearn.ecbf`.

A system's safe set is the intersection of J such sets, C = ∩_j {h_j(x) >= 0}: a `BarrierSet` of named barriers,
each with its own relative degree and gains (the two ends of a track and a pole-angle limit, say). A state is
safe iff every h_j(x) >= 0; the chance constraint over the whole set is in `safelearn.chance`.

Shapes: states x (b, n), actions u (b, m); h (b,), ∇h (b, n), ∇²h (b, n, n); a set's h (b, J).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Self

import numpy as np
import torch
from torch import Tensor

from safelearn.errors import ArgumentError

__all__ = ["AngularSectorBarrier", "Barrier", "BarrierSet", "HalfSpaceBarrier", "check_k_alpha"]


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


def check_k_alpha(
    k_alpha: Sequence[float] | Tensor | np.ndarray, relative_degree: int | None = None, name: str = "k_alpha"
) -> None:
    """Check the ECBF gains k_alpha = (k_1, ..., k_r) (Definition 4, (2.24)).

    k_alpha is valid iff s^r + k_r s^{r-1} + ... + k_1 is Hurwitz (every root has a negative real part),
    i.e. the closed loop η̇ = (𝔉 - 𝔊k_alphaᵀ)η of (2.21)-(2.22) is exponentially stable. Tested exactly with
    the Routh-Hurwitz criterion, so marginal gains such as (1, 0) (roots ±i) are rejected.

    Args:
        k_alpha: (r,) gains; k_1 multiplies h, k_r multiplies L_f^{r-1} h.
        relative_degree: if given, the required length r.
        name: what the messages call it (a system's constructor argument, e.g. ``pole_k_alpha``).

    Raises:
        ArgumentError: wrong shape or length, non-finite entries, or a non-Hurwitz polynomial.
    """
    try:
        k = np.asarray(k_alpha.detach().cpu() if isinstance(k_alpha, Tensor) else k_alpha, dtype=np.float64)
    except (TypeError, ValueError):
        raise ArgumentError(f"{name} must be a sequence of numbers, got {k_alpha!r}") from None
    if k.ndim != 1 or k.size == 0:
        raise ArgumentError(f"{name} must be a non-empty 1-D sequence, got shape {k.shape} ({k_alpha!r})")
    if relative_degree is not None and k.size != relative_degree:
        raise ArgumentError(
            f"{name}={k.tolist()} has length {k.size}, but relative_degree={relative_degree} needs exactly "
            f"{relative_degree} gains"
        )
    if not np.all(np.isfinite(k)):
        raise ArgumentError(f"{name}={k.tolist()} must be finite")
    coefficients = np.concatenate(([1.0], k[::-1]))  # s^r + k_r s^{r-1} + ... + k_1
    if not np.all(_routh_first_column(coefficients) > 0.0):
        r, roots = k.size, np.roots(coefficients)
        example = tuple(math.comb(r, i) for i in range(r))  # (s + 1)^r
        raise ArgumentError(
            f"{name}={k.tolist()} is not Hurwitz: {_polynomial(r)} has roots {np.round(roots, 6).tolist()}; "
            f"all real parts must be < 0 (e.g. {name}={list(example)}, the gains of (s + 1)^{r})"
        )


def _polynomial(r: int) -> str:
    """s^r + k_r s^(r-1) + ... + k_1 written out for this r ("s + k_1", "s^2 + k_2 s + k_1", ...)."""
    power = {0: "", 1: " s"}
    terms = ["s" if r == 1 else f"s^{r}"] + [
        f"k_{i}{power.get(i - 1, f' s^{i - 1}')}" for i in range(r, 0, -1)
    ]
    return " + ".join(terms)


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


class BarrierSet:
    """The safe set C = ∩_j {h_j >= 0} of J named barriers (J >= 1), each with its own relative degree and gains.

    A state is safe iff every h_j(x) >= 0. Iterating yields the barriers in order; ``set[j]`` and ``set["name"]``
    index them.

    Args:
        barriers: a Barrier (a set of one, named ``name``), a sequence of Barriers (named ``h0``, ``h1``, ...
            unless ``names`` is given) or a mapping name -> Barrier (in its order).
        names: one distinct identifier per barrier, for a sequence (metric names: ``eval/min_h/<name>``).
        name: the name of a single barrier.
    """

    def __init__(
        self,
        barriers: Barrier | Sequence[Barrier] | Mapping[str, Barrier],
        names: Sequence[str] | None = None,
        name: str = "h",
    ) -> None:
        if isinstance(barriers, BarrierSet):
            items = list(zip(barriers.names, barriers.barriers, strict=True))
        elif isinstance(barriers, Barrier):
            items = [(name, barriers)]
        elif isinstance(barriers, Mapping):
            items = list(barriers.items())
        elif isinstance(barriers, Sequence) and not isinstance(barriers, str):
            labels = [f"h{j}" for j in range(len(barriers))] if names is None else list(names)
            if len(labels) != len(barriers):
                raise ArgumentError(f"names={names!r} must name each of the {len(barriers)} barriers once")
            items = list(zip(labels, barriers, strict=True))
        else:
            raise ArgumentError(
                f"barriers must be a Barrier, a sequence or a mapping of Barriers; got {barriers!r}"
            )
        if not items:
            raise ArgumentError("a BarrierSet needs at least one barrier; got none")
        for label, barrier in items:
            if not isinstance(barrier, Barrier):
                raise ArgumentError(f"barrier {label!r} must be a Barrier; got {barrier!r}")
            if not (isinstance(label, str) and label.isidentifier()):
                raise ArgumentError(f"barrier name {label!r} must be an identifier such as 'track_right'")
        labels = [label for label, _ in items]
        if len(set(labels)) != len(labels):
            raise ArgumentError(f"barrier names must be distinct; got {labels}")
        self.names: tuple[str, ...] = tuple(labels)
        self.barriers: tuple[Barrier, ...] = tuple(barrier for _, barrier in items)

    def __len__(self) -> int:
        return len(self.barriers)

    def __iter__(self) -> Iterator[Barrier]:
        return iter(self.barriers)

    def __getitem__(self, key: int | str) -> Barrier:
        if isinstance(key, str):
            if key not in self.names:
                raise ArgumentError(f"no barrier named {key!r}; the set has {list(self.names)}")
            return self.barriers[self.names.index(key)]
        return self.barriers[key]

    def __repr__(self) -> str:
        parts = zip(self.names, self.barriers, strict=True)
        inner = ", ".join(f"{name}={type(b).__name__}(r={b.relative_degree})" for name, b in parts)
        return f"BarrierSet({inner})"

    def h(self, x: Tensor) -> Tensor:
        """Every barrier's value: (b, n) -> (b, J)."""
        return torch.stack([barrier.h(x) for barrier in self.barriers], dim=-1)

    def min_h(self, x: Tensor) -> Tensor:
        """The smallest barrier value min_j h_j(x), >= 0 iff x is safe: (b, n) -> (b,)."""
        values = self.h(x)
        return values[..., 0] if len(self) == 1 else values.min(dim=-1).values

    def is_safe(self, x: Tensor) -> Tensor:
        """Membership of C = ∩_j {h_j >= 0}: (b, n) -> (b,) bool."""
        return (self.h(x) >= 0.0).all(dim=-1)

    def with_gains(
        self, k_alpha: Sequence[float] | Sequence[Sequence[float]] | Mapping[str, Sequence[float]]
    ) -> Self:
        """The same barriers with other ECBF gains: one gain vector for every barrier (they must share a relative
        degree), one per barrier in order, or a mapping name -> gains for some of them."""
        if isinstance(k_alpha, Mapping):
            unknown = set(k_alpha) - set(self.names)
            if unknown:
                raise ArgumentError(f"no barriers named {sorted(unknown)}; the set has {list(self.names)}")
            gains = [k_alpha.get(name) for name in self.names]
        elif _per_barrier(k_alpha):
            if len(k_alpha) != len(self):
                raise ArgumentError(
                    f"k_alpha={k_alpha!r}: one gain vector per barrier ({len(self)}) is needed"
                )
            gains = list(k_alpha)
        else:
            degrees = {name: b.relative_degree for name, b in zip(self.names, self.barriers, strict=True)}
            if len(set(degrees.values())) > 1:
                raise ArgumentError(
                    f"k_alpha={k_alpha!r}: one gain vector for every barrier needs one relative degree; these "
                    f"have {degrees}: give a mapping name -> gains (or one vector per barrier)"
                )
            gains = [k_alpha] * len(self)
        barriers = [b if g is None else b.with_gains(g) for b, g in zip(self.barriers, gains, strict=True)]
        return type(self)(dict(zip(self.names, barriers, strict=True)))


def _per_barrier(k_alpha: object) -> bool:
    """Whether gains are one vector per barrier (a 2-D array, or a sequence of sequences, ragged allowed)."""
    if isinstance(k_alpha, Tensor | np.ndarray):
        return k_alpha.ndim == 2
    return len(k_alpha) > 0 and all(
        (isinstance(g, Sequence) and not isinstance(g, str))
        or (isinstance(g, Tensor | np.ndarray) and g.ndim >= 1)
        for g in k_alpha
    )


def as_set(barriers: Barrier | BarrierSet) -> BarrierSet:
    """A BarrierSet (one Barrier becomes a set of one)."""
    return barriers if isinstance(barriers, BarrierSet) else BarrierSet(barriers)
