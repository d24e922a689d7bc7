"""The second-order cone of the CBF-QP (3.17) at one state: G, the exact m = 1 solution, box minimisation.

The chance constraint (3.7) with margin, in ū = [1; u] (thesis (3.17), DESIGN §2.3 and §3):

    G(u) = c(u) + margin = κ ‖Lᵀū‖ + ζ + margin − cᵀū ≤ 0,        c (1+m,), L (1+m, 1+m), κ ≥ 0,

convex in u (m,). Box arguments lo, hi and the reference r = u_ref are (m,) float64 arrays.

    Cone          G, ∇G (m,) and ∇²G (m, m) in numpy, any m.
    Cone1D        G for m = 1 in plain floats (the hot path) with the exact projection: the box minimiser u*
                  of G has a closed form; if G(u*) > 0 the problem is infeasible. Otherwise the feasible set
                  is an interval containing u*, and the projection of r is the root of G between clip(r) and
                  u*: a root of the squared inequality (cᵀū − ζ − margin)² = κ² ūᵀQū, Q = LLᵀ, checked (and
                  if rounding demands, nudged towards u*) so that G ≤ 0 holds for the returned action.
    box_argmin    argmin of G over the box (the fallback): closed form for m = 1, projected Newton for m > 1.
    polish        Newton on the KKT system u − r + λ∇G(u) = 0, G(u) = 0 of an active set (cone + held box
                  faces), refining an admitted near-projection (the cutting planes' answer) to ~1e-9.
"""

import math

import numpy as np


class Cone:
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

    def one_d(self) -> "Cone1D":
        """The same G for m = 1 as a float-only object."""
        (l00, l01), (l10, l11) = self.L.tolist()
        c0, c1 = self.c.tolist()
        return Cone1D(c0, c1, l00, l01, l10, l11, self.kappa, self.zeta, self.margin)


class Cone1D:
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


def polish(cone: Cone, lo: np.ndarray, hi: np.ndarray, r: np.ndarray, u: np.ndarray) -> np.ndarray:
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
    cone: Cone, lo: np.ndarray, hi: np.ndarray, r: np.ndarray, u: np.ndarray, tol: np.ndarray
) -> np.ndarray:
    """One polish attempt of `polish` with the box faces within `tol` of u held; u if it fails."""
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


def box_argmin(cone: Cone, lo: np.ndarray, hi: np.ndarray, start: np.ndarray) -> np.ndarray:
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
    cone: Cone, lo: np.ndarray, hi: np.ndarray, u: np.ndarray, iters: int = 50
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
