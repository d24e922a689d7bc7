"""Speed of the CBF-QP safety filter (3.17): solves per second of `solve_qp_filter`, by method.

m = 1: Mountain Car states from the band where the chance constraint (3.7) of a matrix variate GP (conditioned
on 40 random transitions) changes sign across the action box, with a uniform random u_ref that is NOT admitted
(every call has to repair it: no "unchanged" shortcut); 80% have an admitted action, 20% none (the fallback).

    closed form        the exact m = 1 projection (the default for m = 1)
    clarabel           the SOCP on one Clarabel workspace, set up once and updated per state

m = 2 with J = 1, 2, 4 cones: random cones c (J, 3), L (J, 3, 3) whose joint admitted set is a sizeable part of
the box [-1, 1]² (80%) or empty (20%), u_ref uniform and not admitted.

    clarabel           as above (the default for m > 1); "clarabel (fresh)" sets Clarabel up for every solve

Against the osqp cutting planes Clarabel replaced (issue 26), measured in one run at commit 897caed, the last
with both, on the shared 2-core machine under load (best of 3, 300 instances a row; the cutting planes for J > 1
cut max_j G_j, a benchmark-only adapter: the library had no several-cone path for m > 1):

    m  J  method       solves/s   µs/solve   status differs, Δ distance to u_ref vs the reference
    1  1  closed form    11,723         85   (the reference)
    1  1  clarabel        2,140        467   0  [3.2e-11, 2.4e-09]
    1  1  osqp cuts         843      1,187   0  [-8.9e-16, 7.2e-13]
    2  1  clarabel        3,760        266   (the reference; 240 of 300 solved, 60 fallbacks)
    2  1  osqp cuts         137      7,290   0  [-1.0e-09, -6.8e-11]
    2  2  clarabel        3,261        307   (the reference)
    2  2  osqp cuts          56     17,805   0  [-3.2e-09, 9.1e-03]
    2  4  clarabel        1,901        526   (the reference)
    2  4  osqp cuts          37     27,340   0  [-2.7e-09, 5.9e-06]

Two more runs of the same code gave Clarabel / cutting planes at m = 2 of 20x and 25x (J = 1), 35x and 33x
(J = 2), 95x and 56x (J = 4); this run: 27x, 58x, 51x. With one cone the cutting planes and their polish ended
up to 1e-9 closer to u_ref than Clarabel (whose answers sit up to ~1e-9 inside the cone: its tolerance, and the
shift of 1e-10 per cone in normalised units that keeps them inside); with several cones their inexact rescue
left them up to 9e-3 farther.

Usage: python -m benchmarks.qp_filter [--quick]
"""

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch
from tabulate import tabulate

from safelearn import safety
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv
from safelearn.exploration import QPResult, SOCPWorkspace, solve_qp_filter
from safelearn.models import MatrixVariateGP

DT = torch.float64
CONSTRAINT = ChanceConstraint(0.9, 0.1)  # p, ζ
ZETA = CONSTRAINT.zeta
TARGET = 1e4  # closed-form solves per second
Solver = Callable[..., QPResult]


def mountain_car(count: int, seed: int = 0) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """(c, L, u_ref) for `count` Mountain Car states under a GP with u_ref not admitted: 80% band states
    (some action is admitted: a real projection), 20% states where no action is (the fallback)."""
    env = MountainCarEnv()
    gen = torch.Generator().manual_seed(seed)
    box = torch.tensor([1.4, 0.14], dtype=DT), torch.tensor([-0.8, -0.07], dtype=DT)
    X = torch.rand(40, 2, generator=gen, dtype=DT) * box[0] + box[1]
    U = 2 * torch.rand(40, 1, generator=gen, dtype=DT) - 1
    gp = MatrixVariateGP.from_hyperparameters(
        lengthscale=[0.3, 0.03],
        A=torch.eye(2) * 1e-7,
        Bbar=torch.eye(2),
        noise=1e-4,
        X=X,
        U=U,
        Xdot=env.xdot(X, U),
    )
    band: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    hopeless: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    n_hopeless = count // 5
    while len(band) < count - n_hopeless or len(hopeless) < n_hopeless:
        x = torch.rand(20000, 2, generator=gen, dtype=DT) * box[0] + box[1]
        form = safety.cbc_form(gp, env.barriers[0], x)
        u_ref = 2 * torch.rand(20000, 1, generator=gen, dtype=DT) - 1
        c_ref = safety.chance_constraint(form, u_ref, CONSTRAINT.p, ZETA)
        grid = torch.linspace(-1.0, 1.0, 41, dtype=DT)
        values = torch.stack([safety.chance_constraint(form, u[None], CONSTRAINT.p, ZETA) for u in grid])
        feasible = values.min(0).values < 0  # some (grid) action is admitted
        for target, mask in ((band, form.ok & (c_ref >= 0) & feasible), (hopeless, form.ok & ~feasible)):
            target += [
                (form.c[i], form.L[i], u_ref[i]) for i in torch.nonzero(mask).flatten()[:count].tolist()
            ]
    return band[: count - n_hopeless] + hopeless[:n_hopeless]


def random_cones(cones: int, count: int, seed: int = 0, m: int = 2) -> list[tuple[np.ndarray, ...]]:
    """(c (J, 1+m), L (J, 1+m, 1+m), u_ref (m,)): the joint admitted set min over a grid of max_j c_j = −slack,
    slack > 0 for 80% of the instances and < 0 (empty) for 20%; u_ref uniform in the box and not admitted."""
    rng = np.random.default_rng(seed)
    axis = np.linspace(-1.0, 1.0, 41)
    grid = np.stack(np.meshgrid(*[axis] * m, indexing="ij"), -1).reshape(-1, m)
    ubar = np.concatenate([np.ones((grid.shape[0], 1)), grid], axis=1)  # (N, 1+m)
    kappa = CONSTRAINT.kappa(cones)
    out: list[tuple[np.ndarray, ...]] = []
    while len(out) < count:
        c = rng.normal(size=(cones, 1 + m))
        L = 0.3 * rng.normal(size=(cones, 1 + m, 1 + m))
        values = (
            kappa * np.linalg.norm(np.einsum("ni,jik->jnk", ubar, L), axis=2) + ZETA - c @ ubar.T
        )  # (J, N)
        slack = rng.uniform(0.05, 0.5) if len(out) % 5 else -rng.uniform(0.01, 0.3)
        c[:, 0] += values.max(0).min() + slack  # now min over the grid of max_j c_j = −slack
        u_ref = rng.uniform(-1.0, 1.0, size=m)
        v = np.einsum("i,jik->jk", np.r_[1.0, u_ref], L)
        if (kappa * np.linalg.norm(v, axis=1) + ZETA - c @ np.r_[1.0, u_ref]).max() > 0:
            out.append((c, L, u_ref))
    return out


def measure(solve: Callable[..., QPResult], data: list, repeats: int) -> tuple[float, list[QPResult]]:
    """Best-of-`repeats` wall time per solve, in seconds, and the results of the last repeat."""
    best, results = float("inf"), []
    for _ in range(repeats):
        start = time.perf_counter()
        results = [solve(*d) for d in data]
        best = min(best, (time.perf_counter() - start) / len(data))
    return best, results


def agreement(results: list[QPResult], reference: list[QPResult], u_refs: list) -> str:
    """Statuses that differ, and the range of (distance to u_ref − the reference's) where both solved."""
    differ = sum(a.status != b.status for a, b in zip(results, reference, strict=True))
    gaps = [
        float(np.linalg.norm(a.u.numpy() - np.asarray(r)) - np.linalg.norm(b.u.numpy() - np.asarray(r)))
        for a, b, r in zip(results, reference, u_refs, strict=True)
        if a.status == b.status == "solved"
    ]
    return f"{differ}  [{min(gaps, default=0.0):.1e}, {max(gaps, default=0.0):.1e}]"


def one_input(count: int, repeats: int) -> list[list[str]]:
    """The m = 1 rows: Mountain Car under a GP."""
    data = mountain_car(count)
    kappa, low, high = CONSTRAINT.kappa(), torch.tensor([-1.0], dtype=DT), torch.tensor([1.0], dtype=DT)
    methods = {
        "closed form": dict(method="closed_form"),
        "clarabel": dict(method="clarabel", workspace=SOCPWorkspace()),
    }
    timed = {
        name: measure(
            lambda c, L, u, kw=kw: solve_qp_filter(c, L, kappa, ZETA, low, high, u, **kw), data, repeats
        )
        for name, kw in methods.items()
    }
    exact = timed["closed form"][1]
    rate = 1.0 / timed["closed form"][0]
    verdict = "meets" if rate >= TARGET else "MISSES"
    print(f"m = 1 closed form: {rate:,.0f} solves/s {verdict} the target of {TARGET:,.0f}/s")
    u_refs = [d[2].numpy() for d in data]
    return [
        ["1", "1", name, f"{1.0 / s:,.0f}", f"{s * 1e6:.0f}", agreement(res, exact, u_refs)]
        for name, (s, res) in timed.items()
    ]


def methods_m2(cones: int) -> dict[str, Solver]:
    """The m = 2 solvers for J = `cones`, each (c (J, 3), L (J, 3, 3), u_ref (2,)) -> QPResult."""
    kappa, low, high = CONSTRAINT.kappa(cones), np.full(2, -1.0), np.full(2, 1.0)

    def clarabel(ws: SOCPWorkspace) -> Solver:
        return lambda c, L, u: solve_qp_filter(
            c, L, kappa, ZETA, low, high, u, method="clarabel", workspace=ws
        )

    return {"clarabel": clarabel(SOCPWorkspace()), "clarabel (fresh)": clarabel(SOCPWorkspace(reuse=False))}


def two_inputs(count: int, repeats: int) -> list[list[str]]:
    """The m = 2 rows for J = 1, 2, 4 cones."""
    rows = []
    for cones in (1, 2, 4):
        data = random_cones(cones, count, seed=cones)
        timed = {name: measure(solve, data, repeats) for name, solve in methods_m2(cones).items()}
        reference = timed["clarabel"][1]
        u_refs = [d[2] for d in data]
        solved = sum(r.status == "solved" for r in reference)
        for name, (s, res) in timed.items():
            label = f"{name} ({solved} solved)" if name == "clarabel" else name
            row = ["2", str(cones), label, f"{1.0 / s:,.0f}", f"{s * 1e6:.0f}"]
            rows.append([*row, agreement(res, reference, u_refs)])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="fewer instances and repeats")
    args = parser.parse_args()
    count, repeats = (60, 1) if args.quick else (300, 3)
    rows = one_input(count, repeats) + two_inputs(count, repeats)
    print(f"CBF-QP filter: {count} instances per row, u_ref never admitted, best of {repeats}")
    headers = ["m", "cones", "method", "solves/s", "µs/solve", "status differs, Δ distance to u_ref vs ref"]
    print(tabulate(rows, headers=headers, disable_numparse=True))
    print("reference: the closed form for m = 1, clarabel for m = 2")


if __name__ == "__main__":
    main()
