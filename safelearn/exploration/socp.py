"""The CBF-QP (3.17) as one second-order cone program for any m and any number of cones, solved by Clarabel.

J cones (one per barrier) of the chance constraint (3.7) with margin, in ū = [1; u], u (m,) (DESIGN §2.3):

    G_j(u) = κ‖L_jᵀū‖ + ζ + margin − c_jᵀū ≤ 0   ⇔   (c_jᵀū − ζ − margin, κL_jᵀū) ∈ SOC(2+m),

with c (J, 1+m), L (J, 1+m, 1+m). Two conic programs over the box lo ≤ u ≤ hi (DESIGN §3):

    projection   min_u ½‖u − r‖²   s.t.  (c_jᵀū − ζ − margin, κL_jᵀū) ∈ SOC(2+m) for every j,        (3.17)
    minimax      min_{u,s} s       s.t.  (c_jᵀū − ζ + s, κL_jᵀū) ∈ SOC(2+m) for every j,

the second giving the box action that minimises max_j c_j(u) (the fallback, and the interior point of the
nudge below). In Clarabel's form min ½xᵀPx + qᵀx s.t. Ax + z = b, z ∈ K: the box is the rows [I; −I], b =
[hi; −lo] (NonnegativeConeT(2m)); cone j the rows −[c_j,1:ᵀ; κL_j,1:ᵀ] (−1 in s's column of its first row for
the minimax), b = [c_j0 − ζ − margin; κL_j,0ᵀ] (SecondOrderConeT(2+m)). Each cone's rows are divided by their
largest entry (an SOC is invariant to positive scaling), which equilibrates them without Clarabel's own,
history-dependent equilibration (it keeps the scaling of the first data across updates); so a reused solver
gives the bits of a fresh one. In the projection each cone's first row is then tightened by `shift` (1e-10 in
these units), so that Clarabel's answers end inside despite its tolerance (without it a third of them ended
~1e-10 outside); one still outside is nudged towards the minimax point (`nudge`).

`SOCPWorkspace` builds each program once per (m, J) with A's full pattern (explicit zeros kept, presolve off)
and afterwards only updates q, A's values and b (`DefaultSolver.update`). `Cones.worst` evaluates max_j G_j in
numpy: every answer is checked on it, never taken from the solver's word.
"""

import math

import clarabel
import numpy as np
import scipy.sparse as sp

from safelearn.exploration.base import increment

_SOLVED = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
_INFEASIBLE = (clarabel.SolverStatus.PrimalInfeasible, clarabel.SolverStatus.AlmostPrimalInfeasible)


class Cones:
    """G_j(u) = c_j(u) + margin for J cones at one state, in numpy: c (J, 1+m), L (J, 1+m, 1+m)."""

    def __init__(self, c: np.ndarray, L: np.ndarray, kappa: float, zeta: float, margin: float) -> None:
        self.c, self.L, self.kappa, self.zeta, self.margin = c, L, kappa, zeta, margin
        self.m = c.shape[1] - 1
        self._L0, self._Lu, self._cu = L[:, 0, :], L[:, 1:, :], c[:, 1:]  # L_jᵀū = L0_j + Lu_jᵀu
        self._offset = zeta + margin - c[:, 0]

    def values(self, u: np.ndarray) -> np.ndarray:
        """(J,) G_j(u) for u (m,)."""
        v = self._L0 + u @ self._Lu  # (J, 1+m): L_jᵀū
        return self.kappa * np.sqrt((v * v).sum(1)) + self._offset - self._cu @ u

    def worst(self, u: np.ndarray) -> float:
        """max_j G_j(u): <= 0 iff u is admitted with the margin."""
        return float(self.values(u).max())


class _Program:
    """One of the two conic programs for (m, J), its Clarabel solver set up on the first solve."""

    def __init__(
        self, m: int, cones: int, minimax: bool, settings: clarabel.DefaultSettings, shift: float
    ) -> None:
        n, rows = m + minimax, 2 * m + cones * (2 + m)
        self.m, self.minimax, self.settings, self.shift = m, minimax, settings, shift
        self.A, self.b = np.zeros((rows, n)), np.zeros(rows)
        self.A[:m, :m], self.A[m : 2 * m, :m] = np.eye(m), -np.eye(m)
        pattern = self.A != 0.0
        block = pattern[2 * m :].reshape(cones, 2 + m, n)  # (J, 2+m, n): each cone's rows
        block[:, :, :m] = True
        block[:, 0, m:] = minimax  # s enters the first row of every cone
        self.cols, self.rows = np.nonzero(pattern.T)  # CSC order: by column, then row
        self.indptr = np.searchsorted(self.cols, np.arange(n + 1))
        self.P = sp.csc_matrix(np.zeros((n, n)) if minimax else np.eye(n))  # upper triangle of P
        self.q = np.zeros(n)
        self.cones = [clarabel.NonnegativeConeT(2 * m)] + [clarabel.SecondOrderConeT(2 + m)] * cones
        self.solver: clarabel.DefaultSolver | None = None

    def fill(self, cones: Cones, lo: np.ndarray, hi: np.ndarray, r: np.ndarray | None) -> None:
        """Write the data of one state into A, b and q (r: the reference of the projection)."""
        m, J = self.m, cones.c.shape[0]
        A, b = self.A[2 * m :].reshape(J, 2 + m, -1), self.b[2 * m :].reshape(J, 2 + m)
        A[:, 0, :m] = -cones.c[:, 1:]
        A[:, 1:, :m] = -cones.kappa * cones.L[:, 1:, :].transpose(0, 2, 1)
        b[:, 0] = cones.c[:, 0] - cones.zeta - (0.0 if self.minimax else cones.margin)
        b[:, 1:] = cones.kappa * cones.L[:, 0, :]
        if self.minimax:
            A[:, 0, m] = -1.0
        scale = np.maximum(np.abs(A).max((1, 2)), np.abs(b).max(1))  # (J,)
        scale = np.where(scale > 0.0, scale, 1.0)
        A /= scale[:, None, None]
        b /= scale[:, None]
        if not self.minimax:
            b[:, 0] -= self.shift  # ends strictly inside despite Clarabel's tolerance
        self.b[:m], self.b[m : 2 * m] = hi, -lo
        if self.minimax:
            self.q[m] = 1.0
        else:
            self.q[:] = -r

    def solve(self) -> tuple[str, np.ndarray]:
        """("solved" | "infeasible" | "failed", x (n,)) for the data last filled in."""
        data = self.A[self.rows, self.cols]
        if self.solver is None:
            A = sp.csc_matrix((data, self.rows, self.indptr), shape=self.A.shape)
            self.solver = clarabel.DefaultSolver(self.P, self.q, A, self.b, self.cones, self.settings)
        else:
            self.solver.update(q=self.q, A=data, b=self.b)
        solution = self.solver.solve()
        x = np.array(solution.x, dtype=np.float64)
        if solution.status in _SOLVED and np.isfinite(x).all():
            return "solved", x
        return ("infeasible" if solution.status in _INFEASIBLE else "failed"), x


class SOCPWorkspace:
    """The filter's two Clarabel programs for each (m, J) met so far, set up once and updated in place.

    Args:
        tol: Clarabel's tol_gap_abs, tol_gap_rel and tol_feas.
        shift: tightening of each normalised cone in the projection (module docstring).
        max_iter: Clarabel's interior-point iteration limit.
        reuse: False sets Clarabel up afresh on every solve (the reference of the reuse test).
    """

    def __init__(
        self, tol: float = 1e-10, shift: float = 1e-10, max_iter: int = 100, reuse: bool = True
    ) -> None:
        self.reuse, self.shift = reuse, shift
        self.settings = clarabel.DefaultSettings()
        self.settings.verbose = False
        self.settings.presolve_enable = False  # data updates need it off
        self.settings.equilibrate_enable = False  # _Program.fill scales each cone (module docstring)
        self.settings.max_threads = 1
        self.settings.max_iter = max_iter
        self.settings.tol_gap_abs = self.settings.tol_gap_rel = self.settings.tol_feas = tol
        self._programs: dict[tuple[int, int, bool], _Program] = {}

    def _program(self, cones: Cones, minimax: bool) -> _Program:
        key = (cones.m, cones.c.shape[0], minimax)
        if key not in self._programs or not self.reuse:
            self._programs[key] = _Program(*key, self.settings, self.shift)
        return self._programs[key]

    def project(self, cones: Cones, lo: np.ndarray, hi: np.ndarray, r: np.ndarray) -> tuple[str, np.ndarray]:
        """The projection of r onto {G_j <= 0 for every j} ∩ box: (solver status, u (m,) clipped to the box)."""
        program = self._program(cones, minimax=False)
        program.fill(cones, lo, hi, r)
        status, x = program.solve()
        return status, np.minimum(np.maximum(x, lo), hi) if status == "solved" else x

    def minimise(self, cones: Cones, lo: np.ndarray, hi: np.ndarray) -> tuple[str, np.ndarray]:
        """The box minimiser of max_j G_j: (solver status, u (m,) clipped to the box)."""
        program = self._program(cones, minimax=True)
        program.fill(cones, lo, hi, None)
        status, x = program.solve()
        return status, np.minimum(np.maximum(x[: cones.m], lo), hi) if status == "solved" else x[: cones.m]


def nudge(cones: Cones, u: np.ndarray, interior: np.ndarray) -> np.ndarray:
    """An admitted point of the segment from u (G > 0 by rounding) to an admitted `interior` (G <= 0).

    By convexity max_j G_j(u + t(interior − u)) <= (1 − t)G(u) + tG(interior), so t >= G(u) / (G(u) − G(interior))
    is admitted; a few multiples of it absorb rounding, and `interior` itself is the last resort.
    """
    gu, gi = cones.worst(u), cones.worst(interior)
    t = gu / (gu - gi) if gu > gi else 1.0
    for factor in (1.0, 2.0, 8.0, 64.0):
        z = u + min(factor * t, 1.0) * (interior - u)
        if cones.worst(z) <= 0.0:
            return z
    return interior


def boundary(cones: Cones, outside: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Bisection for the boundary of {max_j G_j <= 0} on the segment [outside, inside]; the admitted end."""
    bad, good = outside, inside
    for _ in range(100):
        mid = 0.5 * (bad + good)
        if cones.worst(mid) <= 0.0:
            good = mid
        else:
            bad = mid
        if np.max(np.abs(good - bad)) <= 1e-12:
            break
    return good


def solve_socp(
    cones: Cones, lo: np.ndarray, hi: np.ndarray, r: np.ndarray, ws: SOCPWorkspace, stats: dict[str, int]
) -> tuple[np.ndarray, str, float]:
    """The filter (3.17) for the reference r: (u (m,), status, max_j G_j(u)), counted in `stats`.

    "unchanged": r itself (in the box and admitted). "solved" only for a u that `Cones.worst` admits: clip(r)
    if admitted, else the projection of r (nudged towards the minimax point if rounding left it just outside),
    or, where Clarabel failed or declared the program infeasible although the minimax point is admitted (a
    sliver within its tolerance), the boundary point on the segment from clip(r) to it ("qp/inexact").
    "fallback": the minimax point, not admitted. "failed": r is not finite (the minimax point is returned), or
    the minimax program failed too (clip(0) is returned). Counters: one of "qp/unchanged", "qp/solves",
    "qp/fallbacks" per result of that status, "qp/failures" per non-finite r and per failed Clarabel solve,
    "qp/socp" per Clarabel solve.
    """
    if not np.isfinite(r).all():
        increment(stats, "qp/failures")
        u, _ = minimiser(cones, lo, hi, ws, stats)
        return u, "failed", cones.worst(u)
    u, status, value = _solve(cones, lo, hi, r, ws, stats)
    if status != "failed":  # a failed one was counted per failed Clarabel solve
        increment(
            stats, {"unchanged": "qp/unchanged", "solved": "qp/solves", "fallback": "qp/fallbacks"}[status]
        )
    return u, status, value


def _solve(
    cones: Cones, lo: np.ndarray, hi: np.ndarray, r: np.ndarray, ws: SOCPWorkspace, stats: dict[str, int]
) -> tuple[np.ndarray, str, float]:
    """`solve_socp` for a finite r, uncounted by status."""
    u0 = np.minimum(np.maximum(r, lo), hi)
    g0 = cones.worst(u0)
    if g0 <= 0.0:  # r is admitted, or r was outside the box and its clip is admitted
        return u0, "unchanged" if np.array_equal(u0, r) else "solved", g0
    status, u = _counted(ws.project(cones, lo, hi, r), stats)
    g = cones.worst(u) if status == "solved" else math.inf
    if g <= 0.0:
        return u, "solved", g
    u_min, g_min = minimiser(cones, lo, hi, ws, stats)
    if not g_min <= 0.0:  # not admitted (or NaN: the minimax program failed)
        return u_min, "fallback" if math.isfinite(g_min) else "failed", cones.worst(u_min)
    if status == "solved":
        u = nudge(cones, u, u_min)
    else:
        increment(stats, "qp/inexact")
        u = boundary(cones, u0, u_min)
    return u, "solved", cones.worst(u)


def minimiser(
    cones: Cones, lo: np.ndarray, hi: np.ndarray, ws: SOCPWorkspace, stats: dict[str, int]
) -> tuple[np.ndarray, float]:
    """The box minimiser of max_j G_j and its value; (clip(0), NaN) if Clarabel fails."""
    status, u = _counted(ws.minimise(cones, lo, hi), stats)
    if status != "solved":
        return np.minimum(np.maximum(np.zeros_like(lo), lo), hi), math.nan
    return u, cones.worst(u)


def _counted(result: tuple[str, np.ndarray], stats: dict[str, int]) -> tuple[str, np.ndarray]:
    increment(stats, "qp/socp")
    if result[0] == "failed":
        increment(stats, "qp/failures")
    return result
