"""Tests of the cone module through the filter: the exact m = 1 projection onto one cone or the intersection of
several (`solve_intersection`, `argmin_max`) against a brute-force grid, and the box minimisation of c."""

import numpy as np
import pytest

from safelearn.exploration import solve_qp_filter
from safelearn.exploration.cone import Cone1D, argmin_max

from .qp_instances import GRIDS, HIGH, KAPPA, LOW, MARGIN, ZETA, cone, cone_set, instance, values

H1 = 2.0 / 40000  # the m = 1 grid's spacing


@pytest.mark.parametrize("cones", [2, 3, 5])
def test_intersection_is_the_projection_on_a_grid(cones: int) -> None:
    """Several cones, m = 1. Solved: admitted, no farther from u_ref than the nearest admitted grid point, and
    within one grid spacing of it. Fallback (no admitted grid point; among them intersections that are empty
    although every cone alone admits actions): the box minimum of max_j c_j on the grid, to rounding."""
    rng = np.random.default_rng(60 + cones)
    empty = 0
    for i in range(45):
        kind = ("feasible", "each", "infeasible")[i % 3]
        c, L, zeta, u_ref = cone_set(rng, 1, cones, kind)
        u_ref = u_ref + np.sign(u_ref) if i % 2 else u_ref  # every other reference outside the box
        res = solve_qp_filter(c, L, KAPPA, zeta, LOW[1], HIGH[1], u_ref, MARGIN, "closed_form")
        grid_values = values(c, L, KAPPA, zeta, GRIDS[1])  # (J, N)
        worst = grid_values.max(0)
        admitted = worst <= -MARGIN
        u = float(res.u[0])
        assert -1.0 <= u <= 1.0
        assert res.c_value == pytest.approx(values(c, L, KAPPA, zeta, res.u.numpy()[None]).max(), abs=1e-12)
        if res.status == "solved":
            d_grid = np.abs(GRIDS[1][admitted, 0] - u_ref[0])
            assert res.c_value <= -MARGIN
            assert d_grid.min() - H1 <= abs(u - u_ref[0]) <= d_grid.min() + 1e-12
        else:
            assert res.status == "fallback" and res.c_value > -MARGIN and not admitted.any()
            assert res.c_value <= worst.min() + 1e-12
            empty += kind == "each" and bool((grid_values.min(1) <= -MARGIN).all())
        assert res.status == {"feasible": "solved", "infeasible": "fallback"}.get(kind, res.status)
    assert empty >= 3, empty


def test_argmin_max_is_the_box_minimum_on_a_grid() -> None:
    """The golden-section minimiser of the convex max_j G_j is the grid's minimum to rounding, also where the
    minimum is a kink between two cones or a box end."""
    rng = np.random.default_rng(7)
    for i in range(40):
        c, L, zeta, _ = cone_set(rng, 1, 2 + i % 3, ("each", "infeasible")[i % 2])
        cones = [Cone1D(*c[j], *L[j].reshape(-1), KAPPA, zeta, 0.0) for j in range(c.shape[0])]
        u = argmin_max(cones, -1.0, 1.0)
        assert -1.0 <= u <= 1.0
        assert max(g(u) for g in cones) <= values(c, L, KAPPA, zeta, GRIDS[1]).max(0).min() + 1e-12


@pytest.mark.parametrize("m", [1, 2])
def test_infeasible_box_falls_back_to_the_c_minimiser(m: int) -> None:
    rng = np.random.default_rng(20 + m)
    stats: dict[str, int] = {}
    for _ in range(30):
        c, L, zeta, u_ref = instance(rng, m, "infeasible")
        res = solve_qp_filter(c, L, KAPPA, zeta, LOW[m], HIGH[m], u_ref, MARGIN, stats=stats)
        grid_min = cone(c, L, KAPPA, zeta, GRIDS[m]).min()
        assert res.status == "fallback"
        assert res.c_value > -MARGIN  # not admitted, and the loop is told so
        assert res.c_value <= grid_min + (1e-12 if m == 1 else 1e-7)
        assert np.all(res.u.numpy() >= LOW[m]) and np.all(res.u.numpy() <= HIGH[m])
    assert stats["qp/fallbacks"] == stats["qp/calls"] == 30
    assert stats.get("qp/solves", 0) == 0


@pytest.mark.parametrize("method", ["closed_form", "clarabel"])
@pytest.mark.parametrize("gap", [1e-3, 1e-5, 1e-9, -1e-4])
def test_intervals_that_miss_each_other_by_a_hair_fall_back_and_overlapping_ones_are_solved(
    gap: float, method: str
) -> None:
    """Two linear cones (L = 0), c_1(u) = u − 0.3 and c_2(u) = 0.3 + gap − u: admitted u <= 0.3 − margin and
    u >= 0.3 + gap + margin, an empty intersection iff gap > −2·margin. Then max_j c_j is smallest at the kink
    u = 0.3 + gap/2, value gap/2: the fallback, never a "solved" action one cone refuses. Otherwise the
    projection of r = 1 is the intersection's upper end, 0.3 − margin."""
    c = np.array([[0.3 + ZETA, -1.0], [ZETA - 0.3 - gap, 1.0]])
    L = np.zeros((2, 2, 2))
    res = solve_qp_filter(c, L, KAPPA, ZETA, LOW[1], HIGH[1], np.array([1.0]), MARGIN, method)
    u = float(res.u[0])
    assert res.c_value == pytest.approx(max(u - 0.3, 0.3 + gap - u), abs=1e-15)
    tol = 1e-12 if method == "closed_form" else 1e-8
    if gap > -2 * MARGIN:
        assert res.status == "fallback" and res.c_value > -MARGIN
        assert res.c_value <= gap / 2 + tol and abs(u - (0.3 + gap / 2)) <= 2 * tol
    else:
        assert res.status == "solved" and res.c_value <= -MARGIN
        assert abs(u - (0.3 - MARGIN)) <= tol


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_cone_whose_slope_equals_its_spread_exactly_is_monotone_and_minimised_at_a_box_end(
    sign: float,
) -> None:
    """κ = 2, L with Q11 = 1 and c₁ = ±2 = ±κ√Q11: G(u) = 2√(0.25 + u²) ∓ 2u + const is monotone (the boundary
    case |c₁| = κ√Q11 of the closed form, where the stationary-point formula would divide by zero). Its box
    minimiser is the end G decreases towards, as a grid says, and the projection is exact there too."""
    cone = Cone1D(0.5, 2.0 * sign, 0.5, 0.0, 0.0, 1.0, 2.0, 0.1, 0.0)  # ‖Lᵀū‖ = hypot(0.5, u)
    grid = np.linspace(-1.0, 1.0, 2001)
    g = np.array([cone(u) for u in grid])
    assert np.all(np.diff(g) * sign < 0)  # strictly decreasing towards the end c₁ points to
    end = 1.0 if sign > 0 else -1.0
    assert cone.argmin(-1.0, 1.0, 0.0) == end == grid[np.argmin(g)]
    u, status = cone.solve(-1.0, 1.0, -end)  # G(±1) = √5 − 2.4 < 0: the root nearest −end is the projection
    admitted = grid[g <= 0]
    assert status == "solved" and cone(u) <= 0.0
    assert u == pytest.approx(admitted.min() if sign > 0 else admitted.max(), abs=1e-3)
