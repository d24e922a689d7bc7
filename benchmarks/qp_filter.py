"""Speed of the CBF-QP safety filter (3.17): solves per second of `solve_qp_filter`, by method.

Instances are typical of Mountain Car: states from the band where the chance constraint (3.7) of a matrix
variate GP (conditioned on 40 random transitions) changes sign across the action box, with a uniform random
u_ref that is NOT admitted (every call has to repair it: no "unchanged" shortcut). Measured in one process:

    closed form        m = 1 exact projection (the default for m = 1)
    osqp (reused)      cutting planes on one osqp workspace, set up once and updated per cut / state
    osqp (fresh)       the same cutting planes with a fresh osqp setup for every QP solve (baseline)

Usage: python -m benchmarks.qp_filter [--quick]
"""

import argparse
import time
from collections.abc import Callable

import torch
from tabulate import tabulate

from safelearn import safety
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv
from safelearn.exploration import CutWorkspace, solve_qp_filter
from safelearn.models import MatrixVariateGP

DT = torch.float64
CONSTRAINT = ChanceConstraint(0.9, 0.1)  # p, ζ
ZETA = CONSTRAINT.zeta
TARGET = 1e4  # closed-form solves per second


def instances(count: int, seed: int = 0) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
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
        form = safety.cbc_form(gp, env.barrier, x)
        u_ref = 2 * torch.rand(20000, 1, generator=gen, dtype=DT) - 1
        c_ref = safety.chance_constraint(form, u_ref, CONSTRAINT.p, ZETA)
        grid = torch.linspace(-1.0, 1.0, 41, dtype=DT)
        c_min = (
            torch.stack([safety.chance_constraint(form, u[None], CONSTRAINT.p, ZETA) for u in grid])
            .min(0)
            .values
        )
        feasible = c_min < 0  # some (grid) action is admitted
        for target, mask in ((band, form.ok & (c_ref >= 0) & feasible), (hopeless, form.ok & ~feasible)):
            target += [
                (form.c[i], form.L[i], u_ref[i]) for i in torch.nonzero(mask).flatten()[:count].tolist()
            ]
    return band[: count - n_hopeless] + hopeless[:n_hopeless]


def measure(
    solve: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], object], data: list, repeats: int
) -> float:
    """Best-of-`repeats` wall time per solve, in seconds."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for c, L, u_ref in data:
            solve(c, L, u_ref)
        best = min(best, (time.perf_counter() - start) / len(data))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="fewer instances and repeats")
    args = parser.parse_args()
    count, repeats = (100, 2) if args.quick else (500, 5)
    data = instances(count)
    kappa = CONSTRAINT.kappa
    low, high = torch.tensor([-1.0], dtype=DT), torch.tensor([1.0], dtype=DT)
    reused, fresh = CutWorkspace(1), CutWorkspace(1, reuse=False)
    stats: dict[str, dict[str, int]] = {"closed form": {}, "osqp (reused)": {}, "osqp (fresh)": {}}
    methods = {
        "closed form": lambda c, L, u: solve_qp_filter(
            c, L, kappa, ZETA, low, high, u, method="closed_form", stats=stats["closed form"]
        ),
        "osqp (reused)": lambda c, L, u: solve_qp_filter(
            c, L, kappa, ZETA, low, high, u, method="osqp", workspace=reused, stats=stats["osqp (reused)"]
        ),
        "osqp (fresh)": lambda c, L, u: solve_qp_filter(
            c, L, kappa, ZETA, low, high, u, method="osqp", workspace=fresh, stats=stats["osqp (fresh)"]
        ),
    }
    exact = [methods["closed form"](*d) for d in data]
    seconds = {name: measure(solve, data, repeats) for name, solve in methods.items()}
    rows = []
    for name, solve in methods.items():
        results = [solve(*d) for d in data]
        agree = max(abs(float(a.u[0]) - float(b.u[0])) for a, b in zip(results, exact, strict=True))
        calls = stats[name]["qp/calls"]
        rows.append(
            [
                name,
                f"{1.0 / seconds[name]:,.0f}",
                f"{seconds[name] * 1e6:.1f}",
                f"{seconds['osqp (fresh)'] / seconds[name]:.1f}x",
                f"{stats[name].get('qp/cuts', 0) / calls:.2f}",
                f"{agree:.1e}",
            ]
        )
    solved = sum(r.status == "solved" for r in exact)
    print(
        f"CBF-QP filter, Mountain Car band states under a GP: {count} instances ({solved} solved, "
        f"{count - solved} fallback), u_ref never admitted, best of {repeats}"
    )
    headers = ["method", "solves/s", "µs/solve", "vs fresh osqp", "osqp solves/call", "max |u − closed form|"]
    print(tabulate(rows, headers=headers, disable_numparse=True))
    rate = 1.0 / seconds["closed form"]
    verdict = "meets" if rate >= TARGET else "MISSES"
    print(f"closed form: {rate:,.0f} solves/s {verdict} the target of {TARGET:,.0f}/s")


if __name__ == "__main__":
    main()
