"""The osqp path of the CBF-QP (3.17) for any m: cutting planes on the cone G of `cone.Cone`.

    min_u ½ ‖u − r‖²   s.t.   lo ≤ u ≤ hi,   G(u_j) + ∇G(u_j)ᵀ(u − u_j) ≤ −shift,  j < k        (3.17)

u, r = u_ref, lo, hi are (m,) float64 arrays; the k cuts are a (k, m) matrix of unit normals and (k,) bounds.
Each iteration linearises G at the current (infeasible) iterate u_k (the cut, a valid outer approximation of
{G ≤ 0} up to the shift; DESIGN §3), adds it as one row of A, and re-solves the QP. The first iterate with
G ≤ 0 is admitted and, because the cuts describe a superset, optimal in distance up to the shift and osqp's
tolerance (its position only to ~√shift); `cone.polish` then recovers the projection to ~1e-9. If no iterate
is admitted within max_iter cuts (or osqp fails), the rescue returns `cone.box_argmin` when it is not admitted
("fallback"), else the boundary point on the segment from the last iterate to it ("qp/inexact"), polished.

`CutWorkspace` sets the QP up once with a fixed number of cut rows (explicit zeros, infinite bounds when
unused); afterwards only q, l, u and the values of A are updated (A's sparsity pattern is kept), and the
duals are reset at each new state (stale duals on ±inf rows stall osqp's duality-gap test). osqp's iterate at
its iteration limit is used when the residuals are below 10·eps (ADMM is slow on slivers along a box face);
any other non-solved status counts as a failure.
"""

import math

import numpy as np
import osqp
import scipy.sparse as sp

from safelearn.errors import ArgumentError
from safelearn.exploration.base import increment
from safelearn.exploration.cone import Cone, box_argmin, polish

_SOLVED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_MAX_ITER = osqp.SolverStatus.OSQP_MAX_ITER_REACHED
_INFEASIBLE = (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)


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
            raise ArgumentError(f"m and max_cuts must be >= 1; got m={m}, max_cuts={max_cuts}")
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


def cutting_planes(
    cone: Cone,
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
        raise ArgumentError(f"workspace is for m={ws.m}, {ws.max_cuts} cuts; need m={m}, max_iter={max_iter}")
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
        increment(stats, "qp/cuts")
        if status in _INFEASIBLE:
            break
        # ADMM is slow on slivers (a cut almost parallel to a box face); its iterate at the iteration limit
        # is still usable when the residuals are small (feasibility is checked on G below anyway).
        usable = status in _SOLVED or (status == _MAX_ITER and residual <= 10.0 * ws.eps)
        if not usable or not np.isfinite(x).all():
            increment(stats, "qp/failures")
            break
        u = np.clip(x, lo, hi)
        if cone.value(u) <= 0.0:
            return polish(cone, lo, hi, r, u), "solved"
    um = box_argmin(cone, lo, hi, np.clip(r, lo, hi))
    if cone.value(um) > 0.0:
        return um, "fallback"
    increment(stats, "qp/inexact")
    bad, good = u, um  # bisection for the boundary on the segment [last iterate, c-minimiser]
    for _ in range(100):
        mid = 0.5 * (bad + good)
        if cone.value(mid) <= 0.0:
            good = mid
        else:
            bad = mid
        if np.max(np.abs(good - bad)) <= 1e-12:
            break
    return polish(cone, lo, hi, r, good), "solved"
