"""The probabilistic CBF-QP safety filter, thesis (3.17) (Algorithm 4).

At one state the chance constraint (3.7) is the second-order cone (DESIGN §2.3)

    c(u) = κ ‖Lᵀū‖ + ζ − cᵀū,   ū = [1; u],   κ = confidence_factor(p, bound),

convex in u. The filter solves

    min_u ½ ‖u − u_ref‖²   s.t.   c(u) ≤ −margin,   low ≤ u ≤ high,                     (3.17)

with u_ref = base.propose(x): a projection of u_ref onto a convex set. `margin > 0` makes the result
strictly admitted (c < 0) despite rounding.

Solvers:
    closed form (m = 1): G(u) = c(u) + margin is a convex function of one variable; its box minimiser u*
        has a closed form. If G(u*) > 0 the problem is infeasible. Otherwise the feasible set is an interval
        containing u*, and the projection of u_ref is the root of G between clip(u_ref) and u*: a root of
        the squared inequality (cᵀū − ζ − margin)² = κ² ūᵀQū, checked (and if rounding demands, nudged
        towards u*) so that G ≤ 0 holds for the returned action.
    osqp (any m): cutting planes. Each iteration linearises G at the current (infeasible) iterate u_k,
        G(u_k) + ∇G(u_k)ᵀ(u − u_k) ≤ −shift (the cut, a valid outer approximation of the feasible set up to
        the shift), adds it as one row of A, and re-solves the QP. The first iterate with G ≤ 0 is admitted
        and, because the cuts describe a superset, optimal in distance up to the shift and osqp's tolerance
        (its position only to ~√shift); a Newton polish on the KKT system of its active set (cone + held
        box faces) then recovers the projection to ~1e-9, kept only if admitted and no farther from u_ref.
        The QP is set up once per workspace with a fixed number of cut rows (explicit zeros, infinite bounds
        when unused); afterwards only q, l, u and the values of A are updated (A's sparsity pattern is
        kept), and the duals are reset at each new state (stale duals on ±inf rows stall osqp's duality-gap
        test). osqp's iterate at its iteration limit is used when the residuals are below 10·eps (ADMM is
        slow on slivers along a box face); any other non-solved status counts as a failure.

Fallback rule (the loop can read it from QPResult.status):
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
import osqp
import scipy.sparse as sp
import torch
from torch import Tensor

from safelearn import safety
from safelearn.barriers import Barrier
from safelearn.exploration.base import BoxLike, Explorer, as_box, as_state
from safelearn.exploration.random_action import RandomExplorer
from safelearn.models.base import DynamicsModel

METHODS = ("auto", "closed_form", "osqp")
STATUSES = ("unchanged", "solved", "fallback", "failed")
STAT_KEYS = ("qp/calls", "qp/unchanged", "qp/solves", "qp/fallbacks", "qp/failures", "qp/inexact", "qp/cuts")
_SOLVED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_MAX_ITER = osqp.SolverStatus.OSQP_MAX_ITER_REACHED
_INFEASIBLE = (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)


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


class CutWorkspace:
    """An osqp QP with the box and `max_cuts` cutting-plane rows, set up once and updated in place.

    Variables u (m,); P = I, q = −u_ref; A = [I_m; C] with C (max_cuts, m) stored densely (explicit zeros), so
    that updating the cut values never changes A's sparsity pattern. Unused cut rows have bounds ±inf.

    Args:
        m: action dimension.
        max_cuts: number of cut rows (the cutting-plane iteration limit).
        eps: osqp eps_abs = eps_rel.
        reuse: False sets osqp up afresh on every solve (the benchmark baseline).
    """

    def __init__(self, m: int, max_cuts: int = 50, eps: float = 1e-6, reuse: bool = True) -> None:
        if m < 1 or max_cuts < 1:
            raise ValueError(f"m and max_cuts must be >= 1; got m={m}, max_cuts={max_cuts}")
        self.m, self.max_cuts, self.reuse, self.eps = m, max_cuts, reuse, eps
        self.settings = dict(
            verbose=False, polishing=False, eps_abs=eps, eps_rel=eps, max_iter=4000, warm_starting=True
        )
        self._P = sp.identity(m, format="csc", dtype=np.float64)
        self._rows = np.zeros((1 + max_cuts, m))  # column j of A = [1 at row j; cut values at rows m..]
        self._rows[0] = 1.0
        indices = np.concatenate([np.r_[j, np.arange(m, m + max_cuts)] for j in range(m)])
        indptr = np.arange(m + 1) * (1 + max_cuts)
        self._A = sp.csc_matrix((self._rows.T.reshape(-1), indices, indptr), shape=(m + max_cuts, m))
        self._l = np.full(m + max_cuts, -np.inf)
        self._u = np.full(m + max_cuts, np.inf)
        self._solver: osqp.OSQP | None = None

    def solve(
        self,
        u_ref: np.ndarray,
        low: np.ndarray,
        high: np.ndarray,
        cuts: np.ndarray,
        bounds: np.ndarray,
        start: np.ndarray | None = None,
    ) -> tuple[int, np.ndarray, float]:
        """Solve min ½‖u − u_ref‖² s.t. low <= u <= high, cuts @ u <= bounds.

        Args:
            u_ref: (m,) reference action.
            low, high: (m,) box.
            cuts: (k, m) cut normals, k <= max_cuts.
            bounds: (k,) cut right-hand sides.
            start: warm start for a new problem (x = start, duals 0). Stale duals of a previous problem
                on rows with infinite bounds would stall osqp's duality-gap termination test.

        Returns:
            (osqp status value, x (m,), max(primal, dual residual)); x is meaningless unless the status is
            solved (or the iteration limit was reached with small residuals).
        """
        m, k = self.m, cuts.shape[0]
        self._rows[1:] = 0.0
        self._rows[1 : 1 + k] = cuts
        self._l[:m], self._u[:m] = low, high
        self._u[m:] = np.inf
        self._u[m : m + k] = bounds
        ax = self._rows.T.reshape(-1)
        if self._solver is None or not self.reuse:
            self._A.data[:] = ax
            self._solver = osqp.OSQP()
            self._solver.setup(self._P, -u_ref, self._A, self._l, self._u, **self.settings)
        else:
            self._solver.update(q=-u_ref, l=self._l, u=self._u, Ax=ax)
            if start is not None:
                self._solver.warm_start(x=start, y=np.zeros(m + self.max_cuts))
        res = self._solver.solve(raise_error=False)
        return (
            int(res.info.status_val),
            np.array(res.x, dtype=np.float64),
            max(res.info.prim_res, res.info.dual_res),
        )


class _Cone:
    """G(u) = κ‖Lᵀū‖ + ζ + margin − cᵀū = c(u) + margin for one state (numpy, any m), with a (sub)gradient."""

    def __init__(self, c: np.ndarray, L: np.ndarray, kappa: float, zeta: float, margin: float) -> None:
        self.L, self.Lt, self.L1 = L, L.T.copy(), L[1:].copy()
        self.cu = c[1:].copy()
        self.kappa, self.offset = kappa, zeta + margin - float(c[0])
        self.c, self.zeta, self.margin = c, zeta, margin

    def value(self, u: np.ndarray) -> float:
        v = self.Lt[:, 0] + self.Lt[:, 1:] @ u
        return self.kappa * math.sqrt(float(v @ v)) + self.offset - float(self.cu @ u)

    def grad(self, u: np.ndarray) -> np.ndarray:
        v = self.Lt[:, 0] + self.Lt[:, 1:] @ u
        nv = math.sqrt(float(v @ v))
        return (self.kappa / nv) * (self.L1 @ v) - self.cu if nv > 0 else -self.cu

    def hess(self, u: np.ndarray) -> np.ndarray | None:
        """∇²G = (κ/‖v‖)·Luᵀ(I − v̂v̂ᵀ)Lu with v = Lᵀū, Lu = ∂v/∂u; 0 if κL = 0; None at a kink (v = 0)."""
        m = u.shape[0]
        if self.kappa == 0.0 or not self.Lt.any():
            return np.zeros((m, m))
        v = self.Lt[:, 0] + self.Lt[:, 1:] @ u
        nv = math.sqrt(float(v @ v))
        if nv == 0.0:
            return None
        Lu = self.Lt[:, 1:]
        w = Lu.T @ (v / nv)
        return (self.kappa / nv) * (Lu.T @ Lu - np.outer(w, w))

    def one_d(self) -> "_Cone1D":
        """The same G for m = 1 as a float-only object."""
        (l00, l01), (l10, l11) = self.L.tolist()
        c0, c1 = self.c.tolist()
        return _Cone1D(c0, c1, l00, l01, l10, l11, self.kappa, self.zeta, self.margin)


class _Cone1D:
    """m = 1 in plain floats (the hot path): G(u) = κ·hypot(L00 + L10u, L01 + L11u) + ζ + margin − c0 − c1u.

    ‖Lᵀū‖ by hypot avoids the cancellation of √(Q00 + 2Q01u + Q11u²); Q = LLᵀ is used only to locate
    the minimiser and the roots, which are then checked on G itself.
    """

    __slots__ = ("a0", "c1", "kappa", "l00", "l01", "l10", "l11", "offset", "q00", "q01", "q11")

    def __init__(
        self,
        c0: float,
        c1: float,
        l00: float,
        l01: float,
        l10: float,
        l11: float,
        kappa: float,
        zeta: float,
        margin: float,
    ) -> None:
        self.c1, self.kappa = c1, kappa
        self.l00, self.l01, self.l10, self.l11 = l00, l01, l10, l11
        self.offset = zeta + margin - c0
        self.a0 = -self.offset  # c0 − ζ − margin
        self.q00, self.q01, self.q11 = l00 * l00 + l01 * l01, l00 * l10 + l01 * l11, l10 * l10 + l11 * l11

    def __call__(self, u: float) -> float:
        return (
            self.kappa * math.hypot(self.l00 + self.l10 * u, self.l01 + self.l11 * u)
            + self.offset
            - self.c1 * u
        )

    def solve(self, lo: float, hi: float, r: float) -> tuple[float, str]:
        """Exact projection of r onto {G <= 0} ∩ [lo, hi]; the box minimiser of G if that set is empty."""
        u0 = min(max(r, lo), hi)
        um = self.argmin(lo, hi, u0)
        if self(um) > 0.0:
            return um, "fallback"
        if self(u0) <= 0.0:  # r was outside the box and its clip is admitted
            return u0, "solved"
        return self.boundary(u0, um), "solved"

    def newton(self, t: float, lo: float, hi: float) -> float:
        """Refine a root t of the squared inequality on G itself (squaring makes double roots ill-conditioned:
        for Q ≈ 0 the root is only accurate to √eps)."""
        for _ in range(3):
            v0, v1 = self.l00 + self.l10 * t, self.l01 + self.l11 * t
            nv = math.hypot(v0, v1)
            slope = (self.kappa * (self.l10 * v0 + self.l11 * v1) / nv if nv > 0 else 0.0) - self.c1
            if slope == 0.0:
                break
            step = self(t) / slope
            t = min(max(t - step, lo), hi)
            if abs(step) <= 4.0 * math.ulp(max(abs(t), 1.0)):
                break
        return t

    def argmin(self, lo: float, hi: float, tie: float) -> float:
        """Box minimiser of G(u) = κ√q(u) − c₁u + const, q(u) = Q00 + 2Q01u + Q11u² (exact).

        With q(u) = Q11 (u − u_c)² + d: if |c₁| >= κ√Q11, G is monotone (minimum at a box end); otherwise the
        stationary point is u_c + c₁ √(d / (Q11 (κ²Q11 − c₁²))), clipped to the box. `tie` is returned when
        G is constant.
        """
        c1, q11 = self.c1, self.q11
        if self.kappa == 0.0 or q11 <= 0.0:
            return hi if c1 > 0 else lo if c1 < 0 else tie
        s = self.kappa * math.sqrt(q11)
        if c1 >= s:
            return hi
        if c1 <= -s:
            return lo
        uc = -self.q01 / q11
        d = max(self.q00 - self.q01 * self.q01 / q11, 0.0)
        return min(max(uc + c1 * math.sqrt(d / (q11 * (s - c1) * (s + c1))), lo), hi)

    def boundary(self, u0: float, um: float) -> float:
        """The root of G between u0 (G > 0) and um (G <= 0), returned with G <= 0.

        Roots of (c₁u + a₀)² − κ²q(u) = 0, a₀ = c₀ − ζ − margin, lying in the segment with c₁u + a₀ >= 0
        (the others solve −(c₁u + a₀) = κ√q); one that rounding leaves at G > 0 is nudged towards um; with no
        usable root, bisection.
        """
        c1, a0, k2 = self.c1, self.a0, self.kappa * self.kappa
        a2, b1, c0 = c1 * c1 - k2 * self.q11, c1 * a0 - k2 * self.q01, a0 * a0 - k2 * self.q00
        if a2 == 0.0:
            roots = [-c0 / (2.0 * b1)] if b1 != 0.0 else []
        else:
            sq = math.sqrt(max(b1 * b1 - a2 * c0, 0.0))
            qq = -(b1 + math.copysign(sq, b1))
            roots = [qq / a2] + ([c0 / qq] if qq != 0.0 else [])
        seg_lo, seg_hi = min(u0, um), max(u0, um)
        step = 1.0 if um > u0 else -1.0
        genuine = [
            t for t in roots if seg_lo <= t <= seg_hi and c1 * t + a0 >= -1e-12 * (abs(a0) + abs(c1 * t))
        ]
        for t in sorted(genuine, key=lambda t: abs(t - u0)):
            t = self.newton(t, seg_lo, seg_hi)
            delta = 4.0 * math.ulp(max(abs(t), 1.0))
            for _ in range(24):
                if self(t) <= 0.0:
                    return t
                t = min(max(t + step * delta, seg_lo), seg_hi)
                delta *= 2.0
        bad, good = u0, um
        for _ in range(200):
            if abs(good - bad) <= 4.0 * math.ulp(max(abs(good), 1.0)):
                break
            mid = 0.5 * (bad + good)
            if self(mid) <= 0.0:
                good = mid
            else:
                bad = mid
        return good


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
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    if method == "closed_form" and m != 1:
        raise ValueError(f"method='closed_form' needs m = 1; got m = {m}")
    if not (margin >= 0 and math.isfinite(margin)):
        raise ValueError(f"margin must be finite and >= 0; got {margin!r}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1; got {max_iter!r}")
    shapes = (_shape(c), _shape(L), _shape(u_ref))
    if shapes != ((1 + m,), (1 + m, 1 + m), (m,)):
        raise ValueError(f"expected c (1+m,), L (1+m, 1+m), u_ref (m,) with m = {m}; got shapes {shapes}")
    stats = {} if stats is None else stats
    _count(stats, "qp/calls")
    c_l, L_l, r_l = _floats(c), _floats(L), _floats(u_ref)
    kappa, zeta = float(kappa), float(zeta)
    if not (all(map(math.isfinite, c_l)) and all(map(math.isfinite, L_l)) and math.isfinite(kappa + zeta)):
        return failed_result(lo, hi, stats)
    if kappa < 0:
        raise ValueError(f"kappa must be >= 0; got {kappa}")
    finite_ref = all(map(math.isfinite, r_l))
    if m == 1 and method != "osqp":
        cone1 = _Cone1D(*c_l, *L_l, kappa, zeta, margin)
        r = r_l[0]
        if not finite_ref:
            _count(stats, "qp/failures")
            u = cone1.argmin(lo[0], hi[0], min(max(0.0, lo[0]), hi[0]))
            return QPResult(torch.tensor([u], dtype=torch.float64), cone1(u) - margin, "failed")
        if lo[0] <= r <= hi[0] and cone1(r) <= 0.0:
            _count(stats, "qp/unchanged")
            return QPResult(_ref_tensor(u_ref), cone1(r) - margin, "unchanged")
        u, status = cone1.solve(lo[0], hi[0], r)
        _count(stats, "qp/solves" if status == "solved" else "qp/fallbacks")
        return QPResult(torch.tensor([u], dtype=torch.float64), cone1(u) - margin, status)
    cone = _Cone(np.array(c_l), np.array(L_l).reshape(1 + m, 1 + m), kappa, zeta, margin)
    lo_np, hi_np, r = np.array(lo), np.array(hi), np.array(r_l)
    if not finite_ref:
        _count(stats, "qp/failures")
        u = _box_argmin(cone, lo_np, hi_np, np.clip(np.zeros(m), lo_np, hi_np))
        return QPResult(torch.from_numpy(u), cone.value(u) - margin, "failed")
    if (r >= lo_np).all() and (r <= hi_np).all() and cone.value(r) <= 0.0:
        _count(stats, "qp/unchanged")
        return QPResult(_ref_tensor(u_ref), cone.value(r) - margin, "unchanged")
    ws = workspace if workspace is not None else CutWorkspace(m, max_cuts=max_iter)
    u, status = _cutting_planes(cone, lo_np, hi_np, r, max_iter, cut_shift, ws, stats)
    _count(stats, "qp/solves" if status == "solved" else "qp/fallbacks")
    return QPResult(torch.from_numpy(u), cone.value(u) - margin, status)


def failed_result(low: list[float], high: list[float], stats: dict[str, int]) -> QPResult:
    """The "failed" result: the box action closest to zero, c_value NaN, counted in "qp/failures"."""
    _count(stats, "qp/failures")
    u = [min(max(0.0, lo), hi) for lo, hi in zip(low, high, strict=True)]
    return QPResult(torch.tensor(u, dtype=torch.float64), math.nan, "failed")


def _cutting_planes(
    cone: _Cone,
    lo: np.ndarray,
    hi: np.ndarray,
    r: np.ndarray,
    max_iter: int,
    cut_shift: float,
    ws: CutWorkspace,
    stats: dict[str, int],
) -> tuple[np.ndarray, str]:
    """osqp cutting planes for (3.17); the rescue (c-minimiser, boundary search) when they do not certify."""
    m = lo.shape[0]
    if ws.m != m or ws.max_cuts < max_iter:
        raise ValueError(f"workspace is for m={ws.m}, {ws.max_cuts} cuts; need m={m}, max_iter={max_iter}")
    u = np.clip(r, lo, hi)
    if cone.value(u) <= 0.0:  # r was outside the box and its clip is admitted
        return u, "solved"
    cuts, bounds = np.zeros((max_iter, m)), np.zeros(max_iter)
    for k in range(max_iter):
        gval, grad = cone.value(u), cone.grad(u)
        norm = float(np.linalg.norm(grad))
        if not (norm > 0.0 and math.isfinite(norm)):
            break  # G(u) > 0 at a stationary point: the box holds no admitted action
        # Cut: ∇Gᵀ(v − u) + G(u) <= 0, normalised to unit normal and tightened by cut_shift.
        cuts[k] = grad / norm
        bounds[k] = float(cuts[k] @ u) - gval / norm - cut_shift
        status, x, residual = ws.solve(r, lo, hi, cuts[: k + 1], bounds[: k + 1], start=u if k == 0 else None)
        _count(stats, "qp/cuts")
        if status in _INFEASIBLE:
            break
        # ADMM is slow on slivers (a cut almost parallel to a box face); its iterate at the iteration limit
        # is still usable when the residuals are small (feasibility is checked on G below anyway).
        usable = status in _SOLVED or (status == _MAX_ITER and residual <= 10.0 * ws.eps)
        if not usable or not np.isfinite(x).all():
            _count(stats, "qp/failures")
            break
        u = np.clip(x, lo, hi)
        if cone.value(u) <= 0.0:
            return _polish(cone, lo, hi, r, u), "solved"
    um = _box_argmin(cone, lo, hi, np.clip(r, lo, hi))
    if cone.value(um) > 0.0:
        return um, "fallback"
    _count(stats, "qp/inexact")
    bad, good = u, um  # bisection for the boundary on the segment [last iterate, c-minimiser]
    for _ in range(100):
        mid = 0.5 * (bad + good)
        if cone.value(mid) <= 0.0:
            good = mid
        else:
            bad = mid
        if np.max(np.abs(good - bad)) <= 1e-12:
            break
    return _polish(cone, lo, hi, r, good), "solved"


def _polish(cone: _Cone, lo: np.ndarray, hi: np.ndarray, r: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Refine an admitted cutting-plane answer u by Newton's method on the KKT system of its active set.

    The cone is active at the optimum (clip(r) is not admitted); the box faces active at u are kept fixed.
    On the free coordinates F solve u_F − r_F + λ∇_F G(u) = 0, G(u) = 0. The refined point is returned only
    if it is in the box, admitted (G <= 0, after nudging towards u if rounding left it outside) and at
    least as close to r as u; otherwise u itself. The cutting planes stop at the first admitted iterate,
    whose distance is optimal only to O(cut_shift) and its position to O(√cut_shift); this recovers ~1e-9.
    """
    best = u
    for rel_tol in (1e-9, 1e-5):  # box faces within rel_tol of u are held (osqp leaves them ~eps off)
        cand = _newton_kkt(cone, lo, hi, r, u, rel_tol * (hi - lo))
        if np.linalg.norm(cand - r) < np.linalg.norm(best - r):
            best = cand
    return best


def _newton_kkt(
    cone: _Cone, lo: np.ndarray, hi: np.ndarray, r: np.ndarray, u: np.ndarray, tol: np.ndarray
) -> np.ndarray:
    """One polish attempt of `_polish` with the box faces within `tol` of u held; u if it fails."""
    at_lo, at_hi = np.abs(u - lo) <= tol, np.abs(u - hi) <= tol
    free = ~(at_lo | at_hi)
    if not free.any():
        return u
    y = np.where(at_lo, lo, np.where(at_hi, hi, u))
    g = cone.grad(y)[free]
    lam = max(float(-(g @ (y[free] - r[free])) / (g @ g)), 0.0) if g @ g > 0 else 0.0
    n_free = int(free.sum())
    for _ in range(20):
        H = cone.hess(y)
        if H is None:
            return u
        g = cone.grad(y)[free]
        res = np.concatenate([y[free] - r[free] + lam * g, [cone.value(y)]])
        if np.max(np.abs(res)) <= 1e-13:
            break
        J = np.zeros((n_free + 1, n_free + 1))
        J[:n_free, :n_free] = np.eye(n_free) + lam * H[np.ix_(free, free)]
        J[:n_free, n_free] = J[n_free, :n_free] = g
        try:
            step = np.linalg.solve(J, -res)
        except np.linalg.LinAlgError:
            return u
        y[free] += step[:n_free]
        lam += float(step[n_free])
        if not np.isfinite(y).all():
            return u
    if lam < 0 or not (np.all(y >= lo) and np.all(y <= hi)):
        return u
    # y sits on the boundary up to rounding. By convexity G(y + t(u − y)) <= (1 − t)G(y) + tG(u), so a step
    # t >= G(y) / (G(y) − G(u)) towards the admitted u is admitted; take a few times that for rounding.
    gy, gu = cone.value(y), cone.value(u)
    t = max(gy, 0.0) / (gy - gu) if gy > 0.0 else 0.0
    z = y
    for factor in (2.0, 8.0, 64.0):
        z = y + min(factor * t, 1.0) * (u - y)
        if cone.value(z) <= 0.0:
            break
    else:
        return u
    return z if np.linalg.norm(z - r) <= np.linalg.norm(u - r) else u


def _box_argmin(cone: _Cone, lo: np.ndarray, hi: np.ndarray, start: np.ndarray) -> np.ndarray:
    """The box action minimising c (the fallback): exact for m = 1; for m > 1 the best of projected Newton
    runs from `start`, the box centre and the corner that maximises the mean cᵀū (and the corners, m <= 4).
    """
    m = lo.shape[0]
    if m == 1:
        return np.array([cone.one_d().argmin(float(lo[0]), float(hi[0]), float(start[0]))])
    corner = np.where(cone.cu > 0, hi, lo)
    best, best_val = start, cone.value(start)
    if m <= 4:
        bits = np.array(np.meshgrid(*[[0.0, 1.0]] * m, indexing="ij")).reshape(m, -1).T
        for cand in lo + (hi - lo) * bits:
            if (val := cone.value(cand)) < best_val:
                best, best_val = cand, val
    for s in (start, 0.5 * (lo + hi), corner):
        cand = _projected_newton(cone, lo, hi, s)
        if (val := cone.value(cand)) < best_val:
            best, best_val = cand, val
    return np.array(best, dtype=np.float64)


def _projected_newton(
    cone: _Cone, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, iters: int = 50
) -> np.ndarray:
    """min G over the box by projected Newton (Bertsekas 1982): Newton steps on the coordinates not held at
    a bound by the gradient, a gradient step where Newton fails, Armijo backtracking along the projected arc.
    """
    u = np.clip(u, lo, hi)
    val = cone.value(u)
    eps = 1e-9 * (hi - lo)
    for _ in range(iters):
        g = cone.grad(u)
        held = ((u <= lo + eps) & (g > 0)) | ((u >= hi - eps) & (g < 0))
        free = ~held
        if not free.any() or np.max(np.abs(g[free])) <= 1e-14:
            break
        d = np.zeros_like(u)
        H = cone.hess(u)
        if H is not None:
            Hf = H[np.ix_(free, free)]
            try:
                d[free] = -np.linalg.solve(
                    Hf + 1e-12 * (np.trace(Hf) + 1.0) * np.eye(int(free.sum())), g[free]
                )
            except np.linalg.LinAlgError:
                d[:] = 0.0
        if not (g @ d < 0) or not np.isfinite(d).all():
            d = np.where(free, -g, 0.0)
        t, improved = 1.0, False
        for _ in range(40):
            z = np.clip(u + t * d, lo, hi)
            zval = cone.value(z)
            if zval <= val + 1e-4 * float(g @ (z - u)):
                improved = True
                break
            t *= 0.5
        if not improved or np.max(np.abs(z - u)) <= 1e-15:
            break
        u, val = z, zval
    return u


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
        as_box(low, high)  # raises the descriptive ValueError
    return lo, hi


def _ref_tensor(u_ref: Tensor | np.ndarray) -> Tensor:
    """u_ref as a new float64 tensor with the same bits."""
    if isinstance(u_ref, Tensor):
        return u_ref.detach().to(torch.float64).clone()
    return torch.tensor(np.asarray(u_ref, dtype=np.float64))


def _count(stats: dict[str, int], key: str) -> None:
    stats[key] = stats.get(key, 0) + 1


class QPFilter(Explorer):
    """Safety filter around another explorer: u = CBF-QP(base.propose(x)) at every call, (3.17).

    (c, L) = safety.cbc_form(model, barrier, x) and κ = safety.confidence_factor(p, bound) give the cone of
    (3.7); `solve_qp_filter` does the rest. The last result (with its status) is kept in `last`.

    Args:
        model: dynamics model (MatrixVariateGP, OracleModel, ...).
        barrier: control barrier function.
        low, high: (m,) action box.
        p: probability threshold of (3.6), in (0, 1).
        zeta: CBC threshold ζ.
        bound: "cantelli" or "gaussian".
        base: explorer proposing u_ref (default RandomExplorer(low, high, seed)).
        seed: seed of the default base explorer (the filter itself is deterministic).
        margin: slack of the constraint, c <= −margin.
        method: "auto" | "closed_form" | "osqp".
        max_iter: cutting-plane iterations.
        eps: osqp eps_abs = eps_rel.
    """

    filters = True
    stat_keys = STAT_KEYS

    def __init__(
        self,
        model: DynamicsModel,
        barrier: Barrier,
        low: BoxLike,
        high: BoxLike,
        p: float,
        zeta: float,
        bound: str = "cantelli",
        base: Explorer | None = None,
        seed: int | torch.Generator = 0,
        margin: float = 1e-6,
        method: str = "auto",
        max_iter: int = 50,
        eps: float = 1e-6,
    ) -> None:
        super().__init__(low, high)
        if method not in METHODS or (method == "closed_form" and self.m != 1):
            raise ValueError(
                f"method must be one of {METHODS} ('closed_form' only for m = 1); got {method!r}"
            )
        if not (margin >= 0 and math.isfinite(margin)):
            raise ValueError(f"margin must be finite and >= 0; got {margin!r}")
        if not math.isfinite(zeta):
            raise ValueError(f"zeta must be finite; got {zeta!r}")
        self.model, self.barrier = model, barrier
        self.p, self.zeta, self.bound = p, float(zeta), bound
        self.kappa = safety.confidence_factor(p, bound)
        self.base = base if base is not None else RandomExplorer(self.low, self.high, seed)
        if self.base.m != self.m:
            raise ValueError(f"base explorer has m={self.base.m}; the filter's box has m={self.m}")
        self.margin, self.method, self.max_iter = float(margin), method, max_iter
        self.workspace = CutWorkspace(self.m, max_cuts=max_iter, eps=eps)
        self.last: QPResult | None = None

    def filter(self, x: Tensor, u_ref: Tensor) -> QPResult:
        """Repair u_ref at state x: x (n,), u_ref (m,) -> QPResult (also stored in `last`)."""
        x = as_state(x)
        form = safety.cbc_form(self.model, self.barrier, x[None])
        if not bool(form.ok[0]):
            _count(self.stats, "qp/calls")
            self.last = failed_result(self.low.tolist(), self.high.tolist(), self.stats)
        else:
            self.last = solve_qp_filter(
                form.c[0],
                form.L[0],
                self.kappa,
                self.zeta,
                self.low,
                self.high,
                u_ref,
                self.margin,
                self.method,
                max_iter=self.max_iter,
                workspace=self.workspace,
                stats=self.stats,
            )
        return self.last

    def propose(self, x: Tensor) -> Tensor:
        """The filtered proposal of the base explorer (Algorithm 4): x (n,) -> u (m,)."""
        return self.filter(x, self.base.propose(x)).u

    def reset(self) -> None:
        """Reset the base explorer's per-episode state."""
        self.base.reset()
        self.last = None
