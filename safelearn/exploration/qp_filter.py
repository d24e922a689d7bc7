"""The probabilistic CBF-QP safety filter, thesis (3.17) (Algorithm 4).

At one state the chance constraint (3.7) is the second-order cone (DESIGN §2.3)

    c(u) = κ ‖Lᵀū‖ + ζ − cᵀū,   ū = [1; u],   κ = confidence_factor(p, bound),

convex in u, with c (1+m,) and L (1+m, 1+m) from safety.cbc_form. The filter solves (DESIGN §3)

    min_u ½ ‖u − u_ref‖²   s.t.   c(u) ≤ −margin,   low ≤ u ≤ high,                     (3.17)

with u_ref = base.propose(x): a projection of u_ref onto a convex set. `margin > 0` makes the result
strictly admitted (c < 0) despite rounding.

Solvers: "closed_form" (m = 1), the exact projection of `cone.Cone1D`; "osqp" (any m), the cutting planes of
`osqp_cuts`; "auto" is the closed form iff m = 1.

Fallback rule (`QPResult.status`, and the status of the filter's `Proposal`):
    "unchanged": u_ref lies in the box and already satisfies c(u_ref) ≤ −margin; it is returned bit for bit.
    "solved":    the returned u satisfies c(u) ≤ −margin (checked by evaluating c) and is the projection of
                 u_ref (if the cutting planes did not certify within max_iter, or osqp failed, the boundary
                 point on the segment from the last iterate to the c-minimiser is returned instead; counted
                 as "qp/inexact").
    "fallback":  no box action satisfies the constraint (the box minimum of c is > −margin). The returned u
                 is the box action that minimises c (the least unsafe one; closed form for m = 1, projected
                 Newton from several starts for m > 1). It is NOT admitted: c_value > −margin.
    "failed":    the constraint data (c, L, κ, ζ) are not finite or the CBC form is not ok: the returned u
                 is the box action closest to zero (clip(0, low, high)) and c_value is NaN. If only u_ref is
                 not finite, the data are still usable and the c-minimising box action is returned (and
                 c_value says whether it is admitted). Nothing is certified: the loop must not apply it as
                 an admitted action.
Counters (`stats`): "qp/calls"; "qp/unchanged", "qp/solves", "qp/fallbacks" (one per result of that status);
"qp/failures" (non-finite inputs, and every osqp solve that ended in an error status or a non-finite x);
"qp/inexact"; "qp/cuts" (osqp solves).
"""

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from safelearn.barriers import Barrier
from safelearn.chance import ChanceConstraint
from safelearn.errors import ArgumentError
from safelearn.exploration.base import BoxLike, Explorer, Proposal, as_box, as_state, increment
from safelearn.exploration.cone import Cone, Cone1D, box_argmin
from safelearn.exploration.osqp_cuts import CutWorkspace, cutting_planes
from safelearn.exploration.random_action import RandomExplorer
from safelearn.models.base import DynamicsModel
from safelearn.safety import CBCForm

METHODS = ("auto", "closed_form", "osqp")
STATUSES = ("unchanged", "solved", "fallback", "failed")
STAT_KEYS = ("qp/calls", "qp/unchanged", "qp/solves", "qp/fallbacks", "qp/failures", "qp/inexact", "qp/cuts")


class QPResult(NamedTuple):
    """Outcome of one filter call.

    Attributes:
        u: (m,) float64 action.
        c_value: c(x, u) of (3.7) at the returned u (without the margin); NaN when status is "failed" and
            the constraint data are not finite.
        status: one of "unchanged", "solved", "fallback", "failed" (module docstring).
    """

    u: Tensor
    c_value: float
    status: str


def solve_qp_filter(
    c: Tensor | np.ndarray,
    L: Tensor | np.ndarray,
    kappa: float,
    zeta: float,
    low: BoxLike,
    high: BoxLike,
    u_ref: Tensor | np.ndarray,
    margin: float = 1e-6,
    method: str = "auto",
    *,
    max_iter: int = 50,
    cut_shift: float = 1e-6,
    workspace: CutWorkspace | None = None,
    stats: dict[str, int] | None = None,
) -> QPResult:
    """The CBF-QP (3.17) at one state: project u_ref onto {c(u) <= −margin} ∩ box.

    Args:
        c: (1+m,) mean coefficients, E[CBC] = cᵀū.
        L: (1+m, 1+m) factor of the variance, Var[CBC] = ‖Lᵀū‖².
        kappa: confidence factor κ >= 0 (safety.confidence_factor).
        zeta: CBC threshold ζ.
        low, high: (m,) action box.
        u_ref: (m,) reference action (the explorer's proposal).
        margin: required slack, c(u) <= −margin (>= 0).
        method: "closed_form" (m = 1 only), "osqp" (cutting planes), or "auto" (closed form iff m = 1).
        max_iter: cutting-plane iterations (osqp solves) before the inexact rescue.
        cut_shift: distance (in action units) by which each normalised cut is tightened, so that iterates
            end strictly inside; bounds the suboptimality of the osqp path.
        workspace: osqp workspace to reuse across calls (a fresh one is made if None).
        stats: counters to increment in place (keys STAT_KEYS).

    Returns:
        QPResult (u (m,) float64, c_value, status); the fallback rule is in the module docstring.
    """
    lo, hi = _box_floats(low, high)
    m = len(lo)
    _check_arguments(m, method, margin, max_iter, (_shape(c), _shape(L), _shape(u_ref)))
    stats = {} if stats is None else stats
    increment(stats, "qp/calls")
    c_l, L_l, r_l = _floats(c), _floats(L), _floats(u_ref)
    kappa, zeta = float(kappa), float(zeta)
    if not (all(map(math.isfinite, c_l)) and all(map(math.isfinite, L_l)) and math.isfinite(kappa + zeta)):
        return failed_result(lo, hi, stats)
    if kappa < 0:
        raise ArgumentError(f"kappa must be >= 0; got {kappa}")
    if m == 1 and method != "osqp":
        cone1 = Cone1D(*c_l, *L_l, kappa, zeta, margin)
        return _closed_form(cone1, margin, lo[0], hi[0], u_ref, r_l[0], stats)
    cone = Cone(np.array(c_l), np.array(L_l).reshape(1 + m, 1 + m), kappa, zeta, margin)
    ws = workspace if workspace is not None else CutWorkspace(m, max_cuts=max_iter)
    return _cut(
        cone, margin, np.array(lo), np.array(hi), u_ref, np.array(r_l), (max_iter, cut_shift, ws), stats
    )


def _cut(
    cone: Cone,
    margin: float,
    lo: np.ndarray,
    hi: np.ndarray,
    u_ref: Tensor | np.ndarray,
    r: np.ndarray,
    solver: tuple[int, float, CutWorkspace],
    stats: dict[str, int],
) -> QPResult:
    """Any m: the projection of u_ref (its values r) by osqp cutting planes (solver: max_iter, cut_shift and the
    workspace)."""
    if not np.isfinite(r).all():
        increment(stats, "qp/failures")
        u = box_argmin(cone, lo, hi, np.clip(np.zeros(len(lo)), lo, hi))
        return QPResult(torch.from_numpy(u), cone.value(u) - margin, "failed")
    if (r >= lo).all() and (r <= hi).all() and cone.value(r) <= 0.0:
        increment(stats, "qp/unchanged")
        return QPResult(_ref_tensor(u_ref), cone.value(r) - margin, "unchanged")
    u, status = cutting_planes(cone, lo, hi, r, *solver, stats)
    increment(stats, "qp/solves" if status == "solved" else "qp/fallbacks")
    return QPResult(torch.from_numpy(u), cone.value(u) - margin, status)


def _check_arguments(
    m: int, method: str, margin: float, max_iter: int, shapes: tuple[tuple[int, ...], ...]
) -> None:
    """Raise an ArgumentError for a method, margin, iteration cap or shapes (c, L, u_ref) `solve_qp_filter`
    cannot take."""
    if method not in METHODS:
        raise ArgumentError(f"method must be one of {METHODS}; got {method!r}")
    if method == "closed_form" and m != 1:
        raise ArgumentError(f"method='closed_form' needs m = 1; got m = {m}")
    if not (margin >= 0 and math.isfinite(margin)):
        raise ArgumentError(f"margin must be finite and >= 0; got {margin!r}")
    if max_iter < 1:
        raise ArgumentError(f"max_iter must be >= 1; got {max_iter!r}")
    if shapes != ((1 + m,), (1 + m, 1 + m), (m,)):
        raise ArgumentError(f"expected c (1+m,), L (1+m, 1+m), u_ref (m,) with m = {m}; got shapes {shapes}")


def _closed_form(
    cone: Cone1D,
    margin: float,
    lo: float,
    hi: float,
    u_ref: Tensor | np.ndarray,
    r: float,
    stats: dict[str, int],
) -> QPResult:
    """The m = 1 filter: the exact projection of u_ref (its value r) onto {c(u) <= −margin} ∩ [lo, hi]."""
    if not math.isfinite(r):
        increment(stats, "qp/failures")
        u = cone.argmin(lo, hi, min(max(0.0, lo), hi))
        return QPResult(torch.tensor([u], dtype=torch.float64), cone(u) - margin, "failed")
    if lo <= r <= hi and cone(r) <= 0.0:
        increment(stats, "qp/unchanged")
        return QPResult(_ref_tensor(u_ref), cone(r) - margin, "unchanged")
    u, status = cone.solve(lo, hi, r)
    increment(stats, "qp/solves" if status == "solved" else "qp/fallbacks")
    return QPResult(torch.tensor([u], dtype=torch.float64), cone(u) - margin, status)


def failed_result(low: list[float], high: list[float], stats: dict[str, int]) -> QPResult:
    """The "failed" result: the box action closest to zero, c_value NaN, counted in "qp/failures"."""
    increment(stats, "qp/failures")
    u = [min(max(0.0, lo), hi) for lo, hi in zip(low, high, strict=True)]
    return QPResult(torch.tensor(u, dtype=torch.float64), math.nan, "failed")


def _floats(t: Tensor | np.ndarray | BoxLike) -> list[float]:
    """Flatten a scalar, vector or matrix to a list of Python floats (cheap for the tiny tensors of one state)."""
    values = t.tolist() if isinstance(t, Tensor | np.ndarray) else np.asarray(t, dtype=np.float64).tolist()
    if not isinstance(values, list):
        return [float(values)]
    if values and isinstance(values[0], list):
        return [float(v) for row in values for v in row]
    return [float(v) for v in values]


def _shape(t: Tensor | np.ndarray | BoxLike) -> tuple[int, ...]:
    return tuple(t.shape) if isinstance(t, Tensor | np.ndarray) else np.shape(t)


def _box_floats(low: BoxLike, high: BoxLike) -> tuple[list[float], list[float]]:
    """Validated action box as two lists of floats (see base.as_box for the rules)."""
    lo, hi = _floats(low), _floats(high)
    ok = (
        len(lo) == len(hi) > 0
        and all(map(math.isfinite, lo + hi))
        and all(a < b for a, b in zip(lo, hi, strict=True))
    )
    if not ok:
        as_box(low, high)  # raises the descriptive ArgumentError
    return lo, hi


def _ref_tensor(u_ref: Tensor | np.ndarray) -> Tensor:
    """u_ref as a new float64 tensor with the same bits."""
    if isinstance(u_ref, Tensor):
        return u_ref.detach().to(torch.float64).clone()
    return torch.tensor(np.asarray(u_ref, dtype=np.float64))


class QPFilter(Explorer):
    """Safety filter around another explorer: u = CBF-QP(base.propose(x).u) at every call, (3.17).

    (c, L) = constraint.form(model, barrier, x) and κ = constraint.kappa give the cone of (3.7);
    `solve_qp_filter` does the rest. `propose` returns the repaired action with the QP's status.

    Args:
        model: dynamics model (MatrixVariateGP, OracleModel, ...).
        barrier: control barrier function.
        low, high: (m,) action box.
        constraint: the chance constraint (3.7).
        base: explorer proposing u_ref (default RandomExplorer(low, high, seed)).
        seed: seed of the default base explorer (the filter itself is deterministic).
        margin: slack of the constraint, c <= −margin.
        method: "auto" | "closed_form" | "osqp".
        max_iter: cutting-plane iterations.
        eps: osqp eps_abs = eps_rel.
    """

    stat_keys = STAT_KEYS

    def __init__(
        self,
        model: DynamicsModel,
        barrier: Barrier,
        low: BoxLike,
        high: BoxLike,
        constraint: ChanceConstraint,
        base: Explorer | None = None,
        seed: int | torch.Generator = 0,
        margin: float = 1e-6,
        method: str = "auto",
        max_iter: int = 50,
        eps: float = 1e-6,
    ) -> None:
        super().__init__(low, high)
        if method not in METHODS or (method == "closed_form" and self.m != 1):
            raise ArgumentError(
                f"method must be one of {METHODS} ('closed_form' only for m = 1); got {method!r}"
            )
        if not (margin >= 0 and math.isfinite(margin)):
            raise ArgumentError(f"margin must be finite and >= 0; got {margin!r}")
        if not isinstance(constraint, ChanceConstraint):
            raise ArgumentError(f"constraint must be a ChanceConstraint; got {constraint!r}")
        self.model, self.barrier, self.constraint = model, barrier, constraint
        self.base = base if base is not None else RandomExplorer(self.low, self.high, seed)
        if self.base.m != self.m:
            raise ArgumentError(f"base explorer has m={self.base.m}; the filter's box has m={self.m}")
        self.margin, self.method, self.max_iter = float(margin), method, max_iter
        self.workspace = CutWorkspace(self.m, max_cuts=max_iter, eps=eps)

    def filter(self, x: Tensor, u_ref: Tensor, form: CBCForm | None = None) -> QPResult:
        """Repair u_ref at state x: x (n,), u_ref (m,) -> QPResult; ``form``: the caller's CBC form at x (batch
        1) under this filter's model and barrier, if it has it (else computed here)."""
        x = as_state(x)
        form = self.constraint.form(self.model, self.barrier, x[None]) if form is None else form
        return self._solve(form, 0, u_ref)

    def filter_batch(self, x: Tensor, u_ref: Tensor) -> list[QPResult]:
        """`filter` at b states with one batched CBC form: x (b, n), u_ref (b, m) -> b QPResults."""
        form = self.constraint.form(self.model, self.barrier, x)
        return [self._solve(form, i, u_ref[i]) for i in range(form.c.shape[0])]

    def _solve(self, form: CBCForm, i: int, u_ref: Tensor) -> QPResult:
        """The QP (3.17) at row i of a CBC form (the failed result where the form is not ok)."""
        if not bool(form.ok[i]):
            increment(self.stats, "qp/calls")
            return failed_result(self.low.tolist(), self.high.tolist(), self.stats)
        return solve_qp_filter(
            form.c[i],
            form.L[i],
            self.constraint.kappa,
            self.constraint.zeta,
            self.low,
            self.high,
            u_ref,
            self.margin,
            self.method,
            max_iter=self.max_iter,
            workspace=self.workspace,
            stats=self.stats,
        )

    def propose(self, x: Tensor) -> Proposal:
        """The filtered proposal of the base explorer (Algorithm 4), with the QP's status: x (n,) -> u (m,)."""
        result = self.filter(x, self.base.propose(x).u)
        return Proposal(result.u, result.status)

    def reset(self) -> None:
        """Reset the base explorer's per-episode state."""
        self.base.reset()
