"""Tests of the osqp cutting planes: the rescue at the iteration limit, and the reused workspace."""

import numpy as np

from safelearn.exploration import CutWorkspace, solve_qp_filter

from .qp_instances import HIGH, KAPPA, LOW, MARGIN, instance


def test_iteration_limit_rescue_still_returns_the_projection() -> None:
    """With one cut only, the rescue (boundary on [last iterate, c-minimiser], then the polish) still admits;
    it is exact when the polish finds the active set, and counted as inexact."""
    rng = np.random.default_rng(6)
    stats: dict[str, int] = {}
    exact = 0
    for _ in range(40):
        c, L, zeta, u_ref = instance(rng, 2, "feasible")
        full = solve_qp_filter(c, L, KAPPA, zeta, LOW[2], HIGH[2], u_ref, MARGIN)
        short = solve_qp_filter(c, L, KAPPA, zeta, LOW[2], HIGH[2], u_ref, MARGIN, max_iter=1, stats=stats)
        assert short.status == "solved" and short.c_value <= -MARGIN
        assert np.linalg.norm(short.u.numpy() - u_ref) >= np.linalg.norm(full.u.numpy() - u_ref) - 1e-9
        exact += bool(np.abs(short.u.numpy() - full.u.numpy()).max() <= 1e-8)
    assert stats["qp/inexact"] >= 10 and stats["qp/cuts"] == 40
    assert exact >= 20, exact


def test_reused_workspace_matches_fresh_setups() -> None:
    """Updating one osqp workspace across states gives the answers of a fresh setup per solve."""
    rng = np.random.default_rng(5)
    reused, fresh = CutWorkspace(2), CutWorkspace(2, reuse=False)
    for i in range(60):
        c, L, zeta, u_ref = instance(rng, 2, ("feasible", "sliver", "infeasible")[i % 3])
        a = solve_qp_filter(c, L, KAPPA, zeta, LOW[2], HIGH[2], u_ref, MARGIN, workspace=reused)
        b = solve_qp_filter(c, L, KAPPA, zeta, LOW[2], HIGH[2], u_ref, MARGIN, workspace=fresh)
        assert a.status == b.status
        np.testing.assert_allclose(a.u.numpy(), b.u.numpy(), atol=1e-8)
