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
        the shift), adds it as one row of A, and re-solves the QP. The first iterate with G ≤ 0 is feasible
        and, because the cuts describe a superset, optimal up to the shift and osqp's tolerance. The QP is set
        up once per workspace with a fixed number of cut rows (explicit zeros, infinite bounds when unused)
        and then only q, l, u and the values of A are updated, keeping A's sparsity pattern.

Fallback rule (the loop can read it from QPResult.status):
    "unchanged": u_ref lies in the box and already satisfies c(u_ref) ≤ −margin; it is returned bit for bit.
    "solved":    the returned u satisfies c(u) ≤ −margin (checked by evaluating c) and is the projection of
                 u_ref (if the cutting planes did not certify within max_iter, or osqp failed, the boundary
                 point on the segment from the last iterate to the c-minimiser is returned instead; counted
                 as "qp/inexact").
    "fallback":  no box action satisfies the constraint (the box minimum of c is > −margin). The returned u
                 is the box action that minimises c (the least unsafe one; closed form for m = 1, L-BFGS-B
                 with several starts for m > 1). It is NOT admitted: c_value >= −margin.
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
import scipy.optimize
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
        self.m, self.max_cuts, self.reuse = m, max_cuts, reuse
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
        self, u_ref: np.ndarray, low: np.ndarray, high: np.ndarray, cuts: np.ndarray, bounds: np.ndarray
    ) -> tuple[int, np.ndarray]:
        """Solve min ½‖u − u_ref‖² s.t. low <= u <= high, cuts @ u <= bounds.

        Args:
            u_ref: (m,) reference action.
            low, high: (m,) box.
            cuts: (k, m) cut normals, k <= max_cuts.
            bounds: (k,) cut right-hand sides.

        Returns:
            (osqp status value, x (m,)); x is meaningless unless the status is solved.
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
        res = self._solver.solve(raise_error=False)
        return int(res.info.status_val), np.array(res.x, dtype=np.float64)


class _Cone:
    """G(u) = κ‖Lᵀū‖ + ζ + margin − cᵀū = c(u) + margin for one state, with its (sub)gradient."""

    def __init__(self, c: np.ndarray, L: np.ndarray, kappa: float, zeta: float, margin: float) -> None:
        self.Lt, self.L1 = L.T.copy(), L[1:].copy()
        self.c0, self.cu = float(c[0]), c[1:].copy()
        self.kappa, self.offset = kappa, zeta + margin - float(c[0])

    def value(self, u: np.ndarray) -> float:
        v = self.Lt[:, 0] + self.Lt[:, 1:] @ u
        return self.kappa * math.sqrt(float(v @ v)) + self.offset - float(self.cu @ u)

    def grad(self, u: np.ndarray) -> np.ndarray:
        v = self.Lt[:, 0] + self.Lt[:, 1:] @ u
        nv = math.sqrt(float(v @ v))
        return (self.kappa / nv) * (self.L1 @ v) - self.cu if nv > 0 else -self.cu

    def fun_grad(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        return self.value(u), self.grad(u)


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
    lo, hi = (t.numpy() for t in as_box(low, high))
    m = lo.shape[0]
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}; got {method!r}")
    if method == "closed_form" and m != 1:
        raise ValueError(f"method='closed_form' needs m = 1; got m = {m}")
    if not (margin >= 0 and math.isfinite(margin)):
        raise ValueError(f"margin must be finite and >= 0; got {margin!r}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1; got {max_iter!r}")
    stats = {} if stats is None else stats
    _count(stats, "qp/calls")
    ref = u_ref if isinstance(u_ref, Tensor) else torch.as_tensor(np.asarray(u_ref, dtype=np.float64))
    ref = ref.detach().to(torch.float64)
    c_np, L_np = _as_numpy(c), _as_numpy(L)
    if c_np.shape != (1 + m,) or L_np.shape != (1 + m, 1 + m) or ref.shape != (m,):
        raise ValueError(
            f"expected c (1+m,), L (1+m, 1+m), u_ref (m,) with m = {m}; "
            f"got c {c_np.shape}, L {L_np.shape}, u_ref {tuple(ref.shape)}"
        )
    kappa, zeta = float(kappa), float(zeta)
    if not (np.isfinite(c_np).all() and np.isfinite(L_np).all() and math.isfinite(kappa) and math.isfinite(zeta)):
        return failed_result(lo, hi, stats)
    if kappa < 0:
        raise ValueError(f"kappa must be >= 0; got {kappa}")
    cone = _Cone(c_np, L_np, kappa, zeta, margin)
    r = ref.numpy()
    if not np.isfinite(r).all():
        _count(stats, "qp/failures")
        u = _box_argmin(cone, lo, hi, np.clip(np.zeros(m), lo, hi))
        return QPResult(torch.from_numpy(u), cone.value(u) - margin, "failed")
    if (r >= lo).all() and (r <= hi).all() and cone.value(r) <= 0.0:
        _count(stats, "qp/unchanged")
        return QPResult(ref.clone(), cone.value(r) - margin, "unchanged")
    if method == "osqp" or (method == "auto" and m > 1):
        u, status = _cutting_planes(cone, lo, hi, r, max_iter, cut_shift, workspace or CutWorkspace(m), stats)
    else:
        u, status = _closed_form(cone, L_np, lo[0], hi[0], r[0])
    _count(stats, "qp/solves" if status == "solved" else "qp/fallbacks")
    return QPResult(torch.from_numpy(u), cone.value(u) - margin, status)


def failed_result(low: np.ndarray, high: np.ndarray, stats: dict[str, int]) -> QPResult:
    """The "failed" result: the box action closest to zero, c_value NaN, counted in "qp/failures"."""
    _count(stats, "qp/failures")
    return QPResult(torch.from_numpy(np.clip(np.zeros_like(low), low, high)), math.nan, "failed")


def _closed_form(cone: _Cone, L: np.ndarray, lo: float, hi: float, r: float) -> tuple[np.ndarray, str]:
    """m = 1: exact projection of r onto {G <= 0} ∩ [lo, hi], or the box minimiser of G if that set is empty."""
    u0 = min(max(r, lo), hi)
    um = _argmin_1d(cone, L, lo, hi, u0)
    g = _scalar_cone(cone)
    if g(um) > 0.0:
        return np.array([um]), "fallback"
    if g(u0) <= 0.0:  # r was outside the box and its clip is admitted
        return np.array([u0]), "solved"
    return np.array([_boundary_1d(cone, L, g, u0, um)]), "solved"


def _scalar_cone(cone: _Cone):  # noqa: ANN202 - a closure over floats, the hot path of the m = 1 filter
    """G as a float -> float function for m = 1 (‖Lᵀū‖ by hypot, no cancellation)."""
    a0, a1, b0, b1 = cone.Lt[0, 0], cone.Lt[0, 1], cone.Lt[1, 0], cone.Lt[1, 1]
    kappa, offset, cu = cone.kappa, cone.offset, float(cone.cu[0])
    return lambda u: kappa * math.hypot(a0 + a1 * u, b0 + b1 * u) + offset - cu * u


def _argmin_1d(cone: _Cone, L: np.ndarray, lo: float, hi: float, tie: float) -> float:
    """Box minimiser of G(u) = κ√q(u) − c₁u + const, q(u) = Q00 + 2Q01u + Q11u² (m = 1, exact).

    With q(u) = Q11 (u − u_c)² + d: if |c₁| >= κ√Q11, G is monotone (minimum at a box end); otherwise the
    stationary point is u_c + c₁ √(d / (Q11 (κ²Q11 − c₁²))), clipped to the box. `tie` is returned when G is
    constant.
    """
    c1, kappa = float(cone.cu[0]), cone.kappa
    q00, q01, q11 = (float(v) for v in (L[0] @ L[0], L[0] @ L[1], L[1] @ L[1]))
    if kappa == 0.0 or q11 <= 0.0:
        return hi if c1 > 0 else lo if c1 < 0 else tie
    s = kappa * math.sqrt(q11)
    if c1 >= s:
        return hi
    if c1 <= -s:
        return lo
    uc = -q01 / q11
    d = max(q00 - q01 * q01 / q11, 0.0)
    w = c1 * math.sqrt(d / (q11 * (s - c1) * (s + c1)))
    return min(max(uc + w, lo), hi)


def _boundary_1d(cone: _Cone, L: np.ndarray, g, u0: float, um: float) -> float:  # noqa: ANN001
    """The root of G between u0 (G > 0) and um (G <= 0) nearest u0, with G <= 0 guaranteed.

    Roots of (c₁u + a₀)² − κ²q(u) = 0, a₀ = c₀ − ζ − margin, in the segment; a root that rounding leaves at
    G > 0 is nudged towards um; with no usable root, bisection.
    """
    kappa, c1 = cone.kappa, float(cone.cu[0])
    a0 = -cone.offset  # c0 − ζ − margin
    q00, q01, q11 = (float(v) for v in (L[0] @ L[0], L[0] @ L[1], L[1] @ L[1]))
    k2 = kappa * kappa
    a2, b1, c0 = c1 * c1 - k2 * q11, c1 * a0 - k2 * q01, a0 * a0 - k2 * q00
    if a2 == 0.0:
        roots = [-c0 / (2.0 * b1)] if b1 != 0.0 else []
    else:
        sq = math.sqrt(max(b1 * b1 - a2 * c0, 0.0))
        qq = -(b1 + math.copysign(sq, b1))
        roots = [qq / a2] + ([c0 / qq] if qq != 0.0 else [])
    seg_lo, seg_hi = min(u0, um), max(u0, um)
    step = 1.0 if um > u0 else -1.0
    # Genuine roots have c₁t + a₀ >= 0 (the others solve −(c₁t + a₀) = κ√q); nearest to u0 first.
    genuine = [t for t in roots if seg_lo <= t <= seg_hi and c1 * t + a0 >= -1e-12 * (abs(a0) + abs(c1 * t))]
    for t in sorted(genuine, key=lambda t: abs(t - u0)):
        # Rounding may leave G(t) a hair above 0: nudge towards um by growing steps (bounded).
        delta = 4.0 * math.ulp(max(abs(t), 1.0))
        for _ in range(24):
            if g(t) <= 0.0:
                return t
            t = min(max(t + step * delta, seg_lo), seg_hi)
            delta *= 2.0
    bad, good = u0, um
    for _ in range(200):
        if abs(good - bad) <= 4.0 * math.ulp(max(abs(good), 1.0)):
            break
        mid = 0.5 * (bad + good)
        if g(mid) <= 0.0:
            good = mid
        else:
            bad = mid
    return good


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
        status, x = ws.solve(r, lo, hi, cuts[: k + 1], bounds[: k + 1])
        _count(stats, "qp/cuts")
        if status in _INFEASIBLE:
            break
        if status not in _SOLVED or not np.isfinite(x).all():
            _count(stats, "qp/failures")
            break
        u = np.clip(x, lo, hi)
        if cone.value(u) <= 0.0:
            return u, "solved"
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
    return good, "solved"


def _box_argmin(cone: _Cone, lo: np.ndarray, hi: np.ndarray, start: np.ndarray) -> np.ndarray:
    """The box action minimising c (the fallback): exact for m = 1, else best of L-BFGS-B from several starts."""
    m = lo.shape[0]
    if m == 1:
        L = cone.Lt.T
        return np.array([_argmin_1d(cone, L, float(lo[0]), float(hi[0]), float(start[0]))])
    corner = np.where(cone.cu > 0, hi, lo)  # minimiser of the mean part −cᵀū
    starts = [start, 0.5 * (lo + hi), corner]
    if m <= 4:
        bits = np.array(np.meshgrid(*[[0.0, 1.0]] * m, indexing="ij")).reshape(m, -1).T
        starts += list(lo + (hi - lo) * bits)
    best, best_val = start, cone.value(start)
    for s in starts:
        res = scipy.optimize.minimize(
            cone.fun_grad,
            s,
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(lo, hi, strict=True)),
            options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 200},
        )
        for cand in (np.clip(res.x, lo, hi), s):
            val = cone.value(cand)
            if math.isfinite(val) and val < best_val:
                best, best_val = cand, val
    return np.array(best, dtype=np.float64)


def _as_numpy(t: Tensor | np.ndarray) -> np.ndarray:
    if isinstance(t, Tensor):
        return t.detach().cpu().to(torch.float64).numpy()
    return np.asarray(t, dtype=np.float64)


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
            raise ValueError(f"method must be one of {METHODS} ('closed_form' only for m = 1); got {method!r}")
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
            self.last = failed_result(self.low.numpy(), self.high.numpy(), self.stats)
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
