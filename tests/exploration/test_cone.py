"""Tests of the cone module through the filter: the exact m = 1 projection and the box minimisation of c."""

import numpy as np
import pytest

from safelearn.exploration import CutWorkspace, solve_qp_filter

from .qp_instances import GRIDS, HIGH, KAPPA, LOW, MARGIN, cone, instance


def test_closed_form_agrees_with_osqp() -> None:
    rng = np.random.default_rng(3)
    workspace = CutWorkspace(1)
    statuses = []
    for i in range(200):
        c, L, zeta, u_ref = instance(rng, 1, ("feasible", "sliver", "infeasible")[i % 3])
        exact = solve_qp_filter(c, L, KAPPA, zeta, LOW[1], HIGH[1], u_ref, MARGIN, "closed_form")
        cuts = solve_qp_filter(c, L, KAPPA, zeta, LOW[1], HIGH[1], u_ref, MARGIN, "osqp", workspace=workspace)
        assert exact.status == cuts.status
        assert float(exact.u[0]) == pytest.approx(float(cuts.u[0]), abs=1e-8)
        statuses.append(exact.status)
    assert statuses.count("solved") > 100 and statuses.count("fallback") > 50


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
