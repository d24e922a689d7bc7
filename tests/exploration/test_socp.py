"""Tests of the Clarabel SOCP of the filter (3.17): against a brute-force grid in u (m = 2, 1 to 4 cones) and the
exact closed form (m = 1, one and several cones); the reused workspace, and the fail-safe rules when Clarabel
fails or rounds an answer just outside the cones."""

import functools
import math
from types import SimpleNamespace

import clarabel
import numpy as np
import pytest
import torch

from safelearn.exploration import SOCPWorkspace, solve_qp_filter
from safelearn.exploration.socp import Cones

from .qp_instances import GRIDS, HIGH, KAPPA, LOW, MARGIN, cone_set, values

H2 = 2.0 / 400  # the m = 2 grid's spacing


def outside(u: np.ndarray) -> np.ndarray:
    """u with its largest coordinate moved out of the box [-1, 1]^m by 1."""
    return u + np.sign(u) * (np.abs(u) == np.abs(u).max())


def socp(c: np.ndarray, L: np.ndarray, zeta: float, u_ref: np.ndarray, ws: SOCPWorkspace, **kw):
    m = u_ref.shape[0]
    return solve_qp_filter(c, L, KAPPA, zeta, LOW[m], HIGH[m], u_ref, MARGIN, "clarabel", workspace=ws, **kw)


@pytest.mark.parametrize("cones", [1, 2, 4])
def test_is_the_projection_on_a_grid(cones: int) -> None:
    """m = 2. Solved: admitted, in the box, no farther from u_ref than the nearest admitted grid point and closer
    than it by at most 3 grid spacings (0.015: thin wedges of the admitted set near the optimum hold no grid
    point next to it), and (g − u)·(u_ref − u) <= 0 for every admitted grid point g (the optimality condition of
    a projection onto a convex set). Fallback: no grid point does better on max_j c_j."""
    rng = np.random.default_rng(40 + cones)
    ws, stats = SOCPWorkspace(), {}
    for i in range(24):
        kind = ("feasible", "infeasible")[i % 3 == 2]
        c, L, zeta, u_ref = cone_set(rng, 2, cones, kind)
        u_ref = outside(u_ref) if i % 2 else u_ref  # every other reference outside the box
        res = socp(c, L, zeta, u_ref, ws, stats=stats)
        u, worst = res.u.numpy(), values(c, L, KAPPA, zeta, GRIDS[2]).max(0)
        assert res.c_value == pytest.approx(values(c, L, KAPPA, zeta, u[None]).max(), abs=1e-12)
        if kind == "infeasible":
            assert res.status == "fallback" and res.c_value > -MARGIN
            assert res.c_value <= worst.min() + 1e-8
            continue
        feasible = GRIDS[2][worst <= -MARGIN]
        d_grid = np.linalg.norm(feasible - u_ref, axis=1)
        d = float(np.linalg.norm(u - u_ref))
        assert res.status == "solved" and res.c_value <= -MARGIN
        assert np.all(u >= LOW[2]) and np.all(u <= HIGH[2])
        assert d <= d_grid.min() + 1e-8 and d >= d_grid.min() - 3 * H2
        assert ((feasible - u) @ (u_ref - u)).max() <= 1e-7
        # hence ‖g − u‖² = d(g)² − d² + 2(g − u)·(u_ref − u) <= d(g)² − d² + 2e-7: u sits next to the best g
        g_best = feasible[d_grid.argmin()]
        assert np.linalg.norm(g_best - u) ** 2 <= d_grid.min() ** 2 - d**2 + 2e-7
    assert stats["qp/solves"] == 16 and stats["qp/fallbacks"] == 8 and stats.get("qp/failures", 0) == 0


@pytest.mark.parametrize("cones", [1, 2, 3])
def test_agrees_with_the_closed_form_for_one_input(cones: int) -> None:
    """m = 1: the same status as the exact projection (`Cone1D`, `cone.solve_intersection`), the same action within
    1e-7 where solved, the same value of max_j c_j within 1e-8 where not (empty intersections too)."""
    rng = np.random.default_rng(50 + cones)
    ws = SOCPWorkspace()
    statuses = []
    for i in range(60):
        c, L, zeta, u_ref = cone_set(rng, 1, cones, ("feasible", "each", "infeasible")[i % 3])
        u_ref = outside(u_ref) if i % 2 else u_ref
        args = (c[0], L[0]) if cones == 1 else (c, L)
        exact = solve_qp_filter(*args, KAPPA, zeta, LOW[1], HIGH[1], u_ref, MARGIN, "closed_form")
        res = socp(*args, zeta, u_ref, ws)
        assert res.status == exact.status, (i, res, exact)
        if res.status == "solved":
            assert res.c_value <= -MARGIN
            assert abs(float(res.u[0] - exact.u[0])) <= 1e-7
        else:
            assert res.c_value == pytest.approx(exact.c_value, abs=1e-8)
        statuses.append(res.status)
    assert statuses.count("solved") >= 20 and statuses.count("fallback") >= 20


def test_reused_workspace_gives_the_bits_of_fresh_setups() -> None:
    """Updating one workspace across states and shapes (m, J) gives exactly the answers of a fresh setup."""
    rng = np.random.default_rng(5)
    reused, fresh = SOCPWorkspace(), SOCPWorkspace(reuse=False)
    for i in range(36):
        m, cones = 1 + i % 2, 1 + i % 3
        c, L, zeta, u_ref = cone_set(rng, m, cones, ("feasible", "infeasible", "each")[i % 3])
        a, b = socp(c, L, zeta, u_ref, reused), socp(c, L, zeta, u_ref, fresh)
        assert a.status == b.status and a.u.numpy().tobytes() == b.u.numpy().tobytes()


@pytest.mark.parametrize(("m", "cones"), [(1, 2), (2, 1), (2, 3), (3, 2)])
def test_a_projection_takes_one_clarabel_solve_its_answer_ending_inside_the_cones(m: int, cones: int) -> None:
    """The projection's cones are tightened by `shift` so that Clarabel's answer ends inside them despite its
    tolerance: every solved call is one Clarabel solve ("qp/socp"), none needs the minimax program and the
    nudge (without the shift about a quarter of them would, with it loosened nearly all)."""
    rng = np.random.default_rng(80 + m)
    ws, stats = SOCPWorkspace(), {}
    for _ in range(20):
        c, L, zeta, u_ref = cone_set(rng, m, cones, "feasible")
        assert socp(c, L, zeta, u_ref, ws, stats=stats).status == "solved"
    assert stats["qp/solves"] == stats["qp/socp"] == 20


class Faulty(SOCPWorkspace):
    """A workspace whose projection answers `answer(cones, exact projection)` instead of Clarabel's."""

    def __init__(self, answer) -> None:
        super().__init__()
        self.answer = answer

    def project(self, cones: Cones, lo: np.ndarray, hi: np.ndarray, r: np.ndarray) -> tuple[str, np.ndarray]:
        return self.answer(cones, super().project(cones, lo, hi, r)[1])


def test_a_solved_answer_just_outside_the_cones_is_nudged_inside() -> None:
    """An answer that rounding left outside the cones (here: moved 1e-7 outward on purpose) is not returned as
    solved: it is moved towards the minimax point until the cones admit it, and stays next to the projection."""

    def outward(cones: Cones, u: np.ndarray) -> tuple[str, np.ndarray]:
        grad = np.array([cones.worst(u + 1e-7 * e) - cones.worst(u) for e in np.eye(cones.m)]) / 1e-7
        return "solved", np.clip(u + 1e-7 * grad / np.linalg.norm(grad), LOW[2], HIGH[2])

    rng = np.random.default_rng(8)
    ws, exact = Faulty(outward), SOCPWorkspace()
    for _ in range(15):
        c, L, zeta, u_ref = cone_set(rng, 2, 2, "feasible")
        res, best = socp(c, L, zeta, u_ref, ws), socp(c, L, zeta, u_ref, exact)
        assert res.status == "solved" and res.c_value <= -MARGIN
        assert np.abs(res.u.numpy() - best.u.numpy()).max() <= 1e-4


def test_clarabel_failures_are_counted_and_fail_safe() -> None:
    """A failed projection with an admitted minimax point: the boundary point towards it (admitted, "solved",
    counted inexact and failed). Both programs failing (an iteration limit of 1): "failed", clip(0)."""
    rng = np.random.default_rng(9)
    ws, stats = Faulty(lambda cones, u: ("failed", np.full_like(u, np.nan))), {}
    for _ in range(10):
        c, L, zeta, u_ref = cone_set(rng, 2, 2, "feasible")
        res = socp(c, L, zeta, u_ref, ws, stats=stats)
        assert res.status == "solved" and res.c_value <= -MARGIN
    assert stats["qp/inexact"] == stats["qp/failures"] == 10 and stats["qp/socp"] == 20
    stuck, stats = SOCPWorkspace(max_iter=1), {}
    low, high = np.array([0.2, -1.0]), np.array([1.0, 1.0])
    res = solve_qp_filter(c, L, KAPPA, zeta, low, high, u_ref, MARGIN, workspace=stuck, stats=stats)
    assert res.status == "failed" and res.u.tolist() == [0.2, 0.0] and np.isfinite(res.c_value)
    assert stats["qp/failures"] == stats["qp/socp"] == 2 and stats.get("qp/solves", 0) == 0


@pytest.mark.parametrize(("low", "high"), [((0.2, -1.0), (1.0, -0.3)), ((-0.9, -1.0), (-0.1, 0.6))])
def test_is_the_projection_on_a_grid_of_a_box_off_the_origin(low: tuple, high: tuple) -> None:
    """m = 2 on boxes whose bounds are not ±1 and that need not hold 0 (the box rows of the SOCP use lo and hi
    separately; on [-1, 1]^m a slip between them is invisible). Solved: admitted, in the box and the nearest
    admitted point of the box's own grid to 1e-8 (to 3 grid spacings from below). Fallback: no admitted grid
    point, and none does better on max_j c_j."""
    rng = np.random.default_rng(70)
    lo, hi = np.array(low), np.array(high)
    axes = [np.linspace(a, b, 301) for a, b in zip(lo, hi, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 2)
    spacing = float(np.max((hi - lo) / 300))
    ws, statuses = SOCPWorkspace(), []
    for i in range(12):
        c, L, zeta, u_ref = cone_set(rng, 2, 1 + i % 3, "feasible")
        res = solve_qp_filter(c, L, KAPPA, zeta, lo, hi, u_ref, MARGIN, "clarabel", workspace=ws)
        u, worst = res.u.numpy(), values(c, L, KAPPA, zeta, grid).max(0)
        assert np.all(u >= lo) and np.all(u <= hi)
        assert res.c_value == pytest.approx(values(c, L, KAPPA, zeta, u[None]).max(), abs=1e-12)
        feasible = grid[worst <= -MARGIN]
        if res.status in ("solved", "unchanged"):
            assert res.c_value <= -MARGIN
            if len(feasible):
                d_grid = np.linalg.norm(feasible - u_ref, axis=1).min()
                d = float(np.linalg.norm(u - u_ref))
                assert d_grid - 3 * spacing <= d <= d_grid + 1e-8
        else:
            assert res.status == "fallback" and len(feasible) == 0
            assert res.c_value <= worst.min() + 1e-8
        statuses.append(res.status)
    assert statuses.count("solved") >= 3 and statuses.count("fallback") >= 1


class Scripted:
    """Clarabel's solver, except that the projection (the program with P != 0) answers a scripted status and x."""

    real = clarabel.DefaultSolver

    def __init__(self, status, x, P, q, A, b, cones, settings) -> None:
        self.solver = self.real(P, q, A, b, cones, settings)
        self.scripted = (status, x) if P.nnz else None

    def update(self, **data) -> None:
        self.solver.update(**data)

    def solve(self):
        solution = self.solver.solve()
        if self.scripted is None:
            return solution
        status, x = self.scripted
        return SimpleNamespace(status=status, x=list(solution.x) if x is None else x)


@pytest.mark.parametrize(
    ("status", "x", "failures"),
    [
        ("Solved", [math.nan, 0.0], 1),  # "solved" with a non-finite x is a failed solve
        ("AlmostPrimalInfeasible", None, 0),  # a declared infeasibility is not a failure
        ("PrimalInfeasible", None, 0),
        ("NumericalError", None, 1),
    ],
)
def test_the_solvers_word_is_classified_before_the_answer_is_used(monkeypatch, status, x, failures) -> None:
    """Whatever Clarabel says about the projection, the minimax point (admitted here) decides: the boundary
    point towards it is returned, admitted, as "solved" and counted inexact; "qp/failures" counts the solves that
    failed (a status neither solved nor infeasible, or an x that is not finite), not declared infeasibilities."""
    monkeypatch.setattr(
        clarabel, "DefaultSolver", functools.partial(Scripted, getattr(clarabel.SolverStatus, status), x)
    )
    rng = np.random.default_rng(11)
    c, L, zeta, u_ref = cone_set(rng, 2, 2, "feasible")
    stats: dict[str, int] = {}
    res = socp(c, L, zeta, u_ref, SOCPWorkspace(), stats=stats)
    assert res.status == "solved" and res.c_value <= -MARGIN and torch.isfinite(res.u).all()
    assert res.c_value == pytest.approx(values(c, L, KAPPA, zeta, res.u.numpy()[None]).max(), abs=1e-12)
    assert stats.get("qp/failures", 0) == failures
    assert stats["qp/inexact"] == 1 and stats["qp/socp"] == 2 and stats["qp/solves"] == 1
