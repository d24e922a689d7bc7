"""The second-order cone of the CBF-QP (3.17) for m = 1: G and the exact solution in closed form.

The chance constraint (3.7) with margin, in ū = [1; u] (thesis (3.17), DESIGN §2.3 and §3):

    G(u) = c(u) + margin = κ ‖Lᵀū‖ + ζ + margin − cᵀū ≤ 0,        c (2,), L (2, 2), κ ≥ 0,

convex in the scalar u; the box is [lo, hi] and the reference r = u_ref (plain floats). Any m is `socp`.

    Cone1D        G in plain floats (the hot path) with the exact projection: the box minimiser u*
                  of G has a closed form; if G(u*) > 0 the problem is infeasible. Otherwise the feasible set
                  is an interval containing u*, and the projection of r is the root of G between clip(r) and
                  u*: a root of the squared inequality (cᵀū − ζ − margin)² = κ² ūᵀQū, Q = LLᵀ, checked (and
                  if rounding demands, nudged towards u*) so that G ≤ 0 holds for the returned action.
    solve_intersection  J cones (a set of barriers): each feasible set is an interval of u, so the
                  projection onto their intersection is exact in closed form; argmin_max the fallback.
"""

import math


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


def solve_intersection(cones: list[Cone1D], lo: float, hi: float, r: float) -> tuple[float, str]:
    """m = 1, J cones: the exact projection of r onto {G_j <= 0 for every j} ∩ [lo, hi], or the fallback.

    Each G_j is convex in u, so {G_j <= 0} ∩ [lo, hi] is an interval [a_j, b_j] about the box minimiser of G_j
    (empty if G_j > 0 there), with ends found by `Cone1D.boundary` (G_j(a_j), G_j(b_j) <= 0). Their intersection is
    [max a_j, min b_j]; a point of it lies in every interval, so by convexity every G_j <= 0 there. The projection
    is r clipped to it ("solved"). Where it is empty: the box minimiser of max_j G_j ("fallback").
    """
    a, b = lo, hi
    for cone in cones:
        um = cone.argmin(lo, hi, min(max(r, lo), hi))
        if cone(um) > 0.0:
            return argmin_max(cones, lo, hi), "fallback"
        a = max(a, lo if cone(lo) <= 0.0 else cone.boundary(lo, um))
        b = min(b, hi if cone(hi) <= 0.0 else cone.boundary(hi, um))
    if a > b:
        return argmin_max(cones, lo, hi), "fallback"
    return min(max(r, a), b), "solved"


def argmin_max(cones: list[Cone1D], lo: float, hi: float) -> float:
    """The box minimiser of the convex max_j G_j(u) (m = 1): golden-section search to a few ulps, compared with
    the box ends and each cone's own minimiser (exact where one cone alone decides)."""

    def worst(u: float) -> float:
        return max(cone(u) for cone in cones)

    candidates = [lo, hi, *(cone.argmin(lo, hi, lo) for cone in cones)]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    left, right = lo, hi
    x1, x2 = right - ratio * (right - left), left + ratio * (right - left)
    f1, f2 = worst(x1), worst(x2)
    for _ in range(200):
        if right - left <= 4.0 * math.ulp(max(abs(left), abs(right), 1.0)):
            break
        if f1 <= f2:
            right, x2, f2 = x2, x1, f1
            x1 = right - ratio * (right - left)
            f1 = worst(x1)
        else:
            left, x1, f1 = x1, x2, f2
            x2 = left + ratio * (right - left)
            f2 = worst(x2)
    candidates.append(0.5 * (left + right))
    return min(candidates, key=worst)
