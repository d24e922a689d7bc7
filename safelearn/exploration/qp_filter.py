"""The probabilistic CBF-QP safety filter, thesis (3.17) (Algorithm 4).

At one state the chance constraint (3.7) of each barrier j of the system's set is a second-order cone
(DESIGN §2.3; the joint constraint of several barriers is `safelearn.chance`)

    c_j(u) = κ ‖L_jᵀū‖ + ζ − c_jᵀū,   ū = [1; u],   κ = ChanceConstraint.kappa(J),

convex in u, with c_j (1+m,) and L_j (1+m, 1+m) from safety.cbc_forms. The filter solves (DESIGN §3)

    min_u ½ ‖u − u_ref‖²   s.t.   c_j(u) ≤ −margin for every j,   low ≤ u ≤ high,          (3.17)

with u_ref = base.propose(x): a projection of u_ref onto a convex set. `margin > 0` makes the result
strictly admitted (c < 0) despite rounding.

Solvers: "closed_form" (m = 1), the exact projection of `cone.Cone1D` (one cone) or onto the intersection of the
cones' intervals (`cone.solve_intersection`, several); "clarabel" (any m, any number of cones), one second-order
cone program solved by Clarabel (`socp`), every answer checked on the cones; "auto" is the closed form for m = 1
and Clarabel for m > 1.

Fallback rule (`QPResult.status`, and the status of the filter's `Proposal`):
    "unchanged": u_ref lies in the box and already satisfies c(u_ref) ≤ −margin; it is returned bit for bit.
    "solved":    the returned u satisfies c(u) ≤ −margin (checked by evaluating c) and is the projection of
                 u_ref (to Clarabel's tolerance, ~1e-9; where Clarabel failed or declared a sliver of admitted
                 actions infeasible, the boundary point on the segment from clip(u_ref) to the c-minimiser is
                 returned instead, counted as "qp/inexact").
    "fallback":  no box action satisfies the constraint (the box minimum of c is > −margin). The returned u
                 is the box action that minimises c = max_j c_j (the least unsafe one; closed form for m = 1,
                 the minimax SOCP for Clarabel). It is NOT admitted: c_value > −margin.
    "failed":    the constraint data (c, L, κ, ζ) are not finite or the CBC form is not ok: the returned u
                 is the box action closest to zero (clip(0, low, high)) and c_value is NaN. If only u_ref is
                 not finite, the data are still usable and the c-minimising box action is returned (and
                 c_value says whether it is admitted); if Clarabel fails on both the projection and the
                 minimax program, clip(0, low, high) with its c_value. Nothing is certified: the loop must not
                 apply it as an admitted action.
Counters (`stats`): "qp/calls"; "qp/unchanged", "qp/solves", "qp/fallbacks" (one per result of that status);
"qp/failures" (non-finite inputs, and every Clarabel solve whose status was neither solved nor almost solved,
or whose x was not finite); "qp/inexact"; "qp/socp" (Clarabel solves).
"""

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from safelearn.barriers import Barrier, BarrierSet, as_set
from safelearn.chance import ChanceConstraint
from safelearn.errors import ArgumentError
from safelearn.exploration.base import BoxLike, Explorer, Proposal, as_box, as_state, increment
from safelearn.exploration.cone import Cone1D, argmin_max, solve_intersection
from safelearn.exploration.random_action import RandomExplorer
from safelearn.exploration.socp import Cones, SOCPWorkspace, solve_socp
from safelearn.models.base import DynamicsModel
from safelearn.safety import SetForm

METHODS = ("auto", "closed_form", "clarabel")
STATUSES = ("unchanged", "solved", "fallback", "failed")
STAT_KEYS = ("qp/calls", "qp/unchanged", "qp/solves", "qp/fallbacks", "qp/failures", "qp/inexact", "qp/socp")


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
    workspace: SOCPWorkspace | None = None,
    stats: dict[str, int] | None = None,
) -> QPResult:
    """The CBF-QP (3.17) at one state: project u_ref onto {c_j(u) <= −margin for every cone j} ∩ box.

    Args:
        c: (1+m,) mean coefficients, E[CBC] = cᵀū; or (J, 1+m), one row per cone (barrier).
        L: (1+m, 1+m) factor of the variance, Var[CBC] = ‖Lᵀū‖²; or (J, 1+m, 1+m).
        kappa: confidence factor κ >= 0 (safety.confidence_factor).
        zeta: CBC threshold ζ.
        low, high: (m,) action box.
        u_ref: (m,) reference action (the explorer's proposal).
        margin: required slack, c(u) <= −margin (>= 0).
        method: "closed_form" (m = 1), "clarabel" (any m), or "auto" (closed form iff m = 1, else Clarabel).
        workspace: Clarabel workspace to reuse across calls (a fresh one is made if None).
        stats: counters to increment in place (keys STAT_KEYS).

    Returns:
        QPResult (u (m,) float64, c_value, status); the fallback rule is in the module docstring.
    """
    lo, hi = _box_floats(low, high)
    m = len(lo)
    cones = _check_arguments(m, method, margin, (_shape(c), _shape(L), _shape(u_ref)))
    stats = {} if stats is None else stats
    increment(stats, "qp/calls")
    c_l, L_l, r_l = _floats(c), _floats(L), _floats(u_ref)
    kappa, zeta = float(kappa), float(zeta)
    if not (all(map(math.isfinite, c_l)) and all(map(math.isfinite, L_l)) and math.isfinite(kappa + zeta)):
        return failed_result(lo, hi, stats)
    if kappa < 0:
        raise ArgumentError(f"kappa must be >= 0; got {kappa}")
    if m > 1 or method == "clarabel":
        return _socp(c_l, L_l, (kappa, zeta, margin), (lo, hi), u_ref, r_l, workspace, stats)
    if cones > 1:  # one cone per barrier
        return _intersection(c_l, L_l, (kappa, zeta, margin), lo[0], hi[0], u_ref, r_l[0], stats)
    cone = Cone1D(*c_l, *L_l, kappa, zeta, margin)
    return _closed_form(cone, margin, lo[0], hi[0], u_ref, r_l[0], stats)


def _socp(
    c_l: list[float],
    L_l: list[float],
    settings: tuple[float, float, float],
    box: tuple[list[float], list[float]],
    u_ref: Tensor | np.ndarray,
    r_l: list[float],
    ws: SOCPWorkspace | None,
    stats: dict[str, int],
) -> QPResult:
    """Any m, any number of cones (c_l, L_l: their flattened (J, 1+m) and (J, 1+m, 1+m); settings: κ, ζ and the
    margin): the SOCP of `socp.solve_socp` for u_ref (its values r_l)."""
    m = len(box[0])
    J = len(c_l) // (1 + m)
    cones = Cones(np.array(c_l).reshape(J, 1 + m), np.array(L_l).reshape(J, 1 + m, 1 + m), *settings)
    ws = ws if ws is not None else SOCPWorkspace()
    u, status, value = solve_socp(cones, np.array(box[0]), np.array(box[1]), np.array(r_l), ws, stats)
    u_out = _ref_tensor(u_ref) if status == "unchanged" else torch.from_numpy(u)
    return QPResult(u_out, value - cones.margin, status)


def _check_arguments(m: int, method: str, margin: float, shapes: tuple[tuple[int, ...], ...]) -> int:
    """The number of cones J, or an ArgumentError for a method, margin or shapes (c, L, u_ref)
    `solve_qp_filter` cannot take (c (1+m,) or (J, 1+m), L (1+m, 1+m) or (J, 1+m, 1+m))."""
    c_shape, L_shape, u_shape = shapes
    cones = 1
    if len(c_shape) == 2:  # (J, 1+m): one cone per barrier
        cones, c_shape = c_shape[0], c_shape[1:]
        if L_shape[:1] != (cones,) or cones < 1:
            raise ArgumentError(f"c (J, 1+m) and L (J, 1+m, 1+m) need the same J >= 1; got {shapes[:2]}")
        L_shape = L_shape[1:]
    shapes = (c_shape, L_shape, u_shape)
    if method not in METHODS:
        raise ArgumentError(f"method must be one of {METHODS}; got {method!r}")
    if method == "closed_form" and m != 1:
        raise ArgumentError(f"method='closed_form' needs m = 1; got m = {m}")
    if not (margin >= 0 and math.isfinite(margin)):
        raise ArgumentError(f"margin must be finite and >= 0; got {margin!r}")
    if shapes != ((1 + m,), (1 + m, 1 + m), (m,)):
        raise ArgumentError(f"expected c (1+m,), L (1+m, 1+m), u_ref (m,) with m = {m}; got shapes {shapes}")
    return cones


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


def _intersection(
    c_l: list[float],
    L_l: list[float],
    settings: tuple[float, float, float],
    lo: float,
    hi: float,
    u_ref: Tensor | np.ndarray,
    r: float,
    stats: dict[str, int],
) -> QPResult:
    """The m = 1 filter with J cones (c_l, L_l: their flattened (J, 2) and (J, 2, 2); settings: κ, ζ and the
    margin): the exact projection of u_ref (its value r) onto the intersection of their intervals."""
    kappa, zeta, margin = settings
    cones = [
        Cone1D(*c_l[2 * j : 2 * j + 2], *L_l[4 * j : 4 * j + 4], kappa, zeta, margin)
        for j in range(len(c_l) // 2)
    ]

    def worst(u: float) -> float:
        return max(cone(u) for cone in cones)

    if not math.isfinite(r):
        increment(stats, "qp/failures")
        u = argmin_max(cones, lo, hi)
        return QPResult(torch.tensor([u], dtype=torch.float64), worst(u) - margin, "failed")
    if lo <= r <= hi and worst(r) <= 0.0:
        increment(stats, "qp/unchanged")
        return QPResult(_ref_tensor(u_ref), worst(r) - margin, "unchanged")
    u, status = solve_intersection(cones, lo, hi, r)
    increment(stats, "qp/solves" if status == "solved" else "qp/fallbacks")
    return QPResult(torch.tensor([u], dtype=torch.float64), worst(u) - margin, status)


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
        if values[0] and isinstance(values[0][0], list):  # (J, 1+m, 1+m): one matrix per cone
            return [float(v) for matrix in values for row in matrix for v in row]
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

    (c_j, L_j) = constraint.form(model, barriers, x) and κ = constraint.kappa(J) give one cone of (3.7) per
    barrier; `solve_qp_filter` does the rest. `propose` returns the repaired action with the QP's status.

    Args:
        model: dynamics model (MatrixVariateGP, OracleModel, ...).
        barriers: the control barrier functions (a BarrierSet, or one Barrier).
        low, high: (m,) action box.
        constraint: the chance constraint (3.7).
        base: explorer proposing u_ref (default RandomExplorer(low, high, seed)).
        seed: seed of the default base explorer (the filter itself is deterministic).
        margin: slack of the constraint, c <= −margin.
        method: "auto" | "closed_form" | "clarabel" (solve_qp_filter).
    """

    stat_keys = STAT_KEYS

    def __init__(
        self,
        model: DynamicsModel,
        barriers: Barrier | BarrierSet,
        low: BoxLike,
        high: BoxLike,
        constraint: ChanceConstraint,
        base: Explorer | None = None,
        seed: int | torch.Generator = 0,
        margin: float = 1e-6,
        method: str = "auto",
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
        self.model, self.barriers, self.constraint = model, as_set(barriers), constraint
        self.base = base if base is not None else RandomExplorer(self.low, self.high, seed)
        if self.base.m != self.m:
            raise ArgumentError(f"base explorer has m={self.base.m}; the filter's box has m={self.m}")
        self.margin, self.method = float(margin), method
        self.workspace = SOCPWorkspace()

    def filter(self, x: Tensor, u_ref: Tensor, form: SetForm | None = None) -> QPResult:
        """Repair u_ref at state x: x (n,), u_ref (m,) -> QPResult; ``form``: the caller's CBC forms at x (batch
        1) under this filter's model and barriers, if it has them (else computed here)."""
        x = as_state(x)
        form = self.constraint.form(self.model, self.barriers, x[None]) if form is None else form
        return self._solve(form, 0, u_ref)

    def filter_batch(self, x: Tensor, u_ref: Tensor) -> list[QPResult]:
        """`filter` at b states with one batched CBC form: x (b, n), u_ref (b, m) -> b QPResults."""
        form = self.constraint.form(self.model, self.barriers, x)
        return [self._solve(form, i, u_ref[i]) for i in range(form.c.shape[0])]

    def _solve(self, form: SetForm, i: int, u_ref: Tensor) -> QPResult:
        """The QP (3.17) at row i of the CBC forms (the failed result where a barrier's form is not ok)."""
        if not bool(form.ok[i].all()):
            increment(self.stats, "qp/calls")
            return failed_result(self.low.tolist(), self.high.tolist(), self.stats)
        J = form.c.shape[1]
        return solve_qp_filter(
            form.c[i, 0] if J == 1 else form.c[i],
            form.L[i, 0] if J == 1 else form.L[i],
            self.constraint.kappa(J),
            self.constraint.zeta,
            self.low,
            self.high,
            u_ref,
            self.margin,
            self.method,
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
