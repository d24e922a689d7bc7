"""Speed of GP training: the MAP fit by L-BFGS to convergence against a fixed budget of 200 Adam steps.

Data: noise-free Euler transitions of Mountain Car (n = 2, m = 1) uniform in the README's box
[-1.1, 0] × [-0.06, 0.06], u ~ U(-1, 1), and of the pendulum (θ ~ U(0.4, 2π − 0.4), ω ~ U(-3, 3),
u ~ U(±7.5)). Measured in one process, best of `repeats` wall times, each fit on a fresh model unless warm:

    adam (baseline)   MatrixVariateGP(n, m, iterations=200, optimizer="adam", lr=0.1, warm_start=False):
                      the fixed budget the experiments used before (the same objective, one evaluation per step)
    lbfgs cold        MatrixVariateGP(n, m): the constructor defaults, a first fit (data-based start)
    warm, same data   the default model refitted on the data it was fitted on
    warm, +20% data   the default model fitted on the first k/1.2 transitions, then refitted on all k (as an
                      experiment's refit after an episode)

and J, the per-datum objective (log p(Y) + log priors) / (kn), of the Adam and the L-BFGS fit. The target is a
cold fit at k = 500 at least 5x faster than the 200 Adam steps.

``--against REV`` also times the fit of the code at commit REV (default 0e7695c, the last before this training,
with the model config its experiments used: 200 Adam steps from a data-based start) against the working tree's
default fit, on the same Mountain Car data at k = 500: each in a fresh subprocess with this process's environment
(the pinned numerics), REV's `safelearn/` unpacked by `git archive` into a temporary directory.

Usage: python -m benchmarks.gp_fit [--quick] [--against REV]
"""

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tabulate import tabulate

from safelearn.envs import MountainCarEnv, PendulumEnv
from safelearn.models.mvgp import MatrixVariateGP

DT = torch.float64
TARGET = 5.0  # cold L-BFGS fit vs 200 Adam steps at k = 500
ROOT = Path(__file__).resolve().parents[1]
BEFORE = "0e7695c"  # the last commit before the MAP training (issue 17)
# the model its experiments used (conf/model/mvgp.yaml at BEFORE)
BEFORE_MODEL = "MatrixVariateGP(2, 1, iterations=200, optimizer='adam', lr=0.1, warm_start=False)"
TIMER = """
import sys, time, torch
from safelearn.models.mvgp import MatrixVariateGP
X, U, Xdot = torch.load(sys.argv[1])
make = lambda: {model}
make().fit(X[:30], U[:30], Xdot[:30])  # warm-up (gpytorch, autograd)
best = float("inf")
for _ in range(int(sys.argv[2])):
    start = time.perf_counter()
    make().fit(X, U, Xdot)
    best = min(best, time.perf_counter() - start)
print(best)
"""


def car_data(k: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    env = MountainCarEnv()
    X = torch.tensor([-1.1, -0.06], dtype=DT) + torch.tensor([1.1, 0.12], dtype=DT) * torch.rand(
        k, 2, generator=gen, dtype=DT
    )
    U = 2 * torch.rand(k, 1, generator=gen, dtype=DT) - 1
    return X, U, env.xdot(X, U)


def pendulum_data(k: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    env = PendulumEnv()
    X = torch.rand(k, 2, generator=gen, dtype=DT) * torch.tensor([2 * math.pi - 0.8, 6.0], dtype=DT)
    X = X + torch.tensor([0.4, -3.0], dtype=DT)
    U = (2 * torch.rand(k, 1, generator=gen, dtype=DT) - 1) * env.u_max
    return X, U, env.xdot(X, U)


def best_of(repeats: int, run: Callable[[], MatrixVariateGP]) -> tuple[float, MatrixVariateGP]:
    """Best wall time of `repeats` calls (the machine is shared) and the model of the last call."""
    best, model = math.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        model = run()
        best = min(best, time.perf_counter() - start)
    return best, model


def objective(gp: MatrixVariateGP) -> float:
    """J = (log p(Y) + Σ log p(θ)) / (kn) at the model's hyperparameters."""
    with torch.no_grad():
        value = gp.log_marginal_likelihood() + gp.hyper.log_prior()
    return float(value) / (gp.num_points * gp.n)


def measure(data: tuple[torch.Tensor, ...], repeats: int) -> dict[str, object]:
    """Seconds and fit records of the four fits (module docstring) on data X, U, Xdot."""
    X, U, Xdot = data
    k = X.shape[0]
    first = round(k / 1.2)

    def grown() -> MatrixVariateGP:
        gp = MatrixVariateGP(2, 1).fit(X[:first], U[:first], Xdot[:first])
        start = time.perf_counter()
        gp.fit(X, U, Xdot)
        gp.refit_seconds = time.perf_counter() - start
        return gp

    adam_s, adam = best_of(
        repeats,
        lambda: MatrixVariateGP(2, 1, iterations=200, optimizer="adam", lr=0.1, warm_start=False).fit(*data),
    )
    cold_s, cold = best_of(repeats, lambda: MatrixVariateGP(2, 1).fit(*data))
    cold_info = cold.fit_info
    same_s, same = best_of(repeats, lambda: cold.fit(*data))
    grown_models = [grown() for _ in range(repeats)]
    return {
        "adam": adam_s,
        "cold": cold_s,
        "same": same_s,
        "grown": min(gp.refit_seconds for gp in grown_models),
        "cold_info": cold_info,
        "same_info": same.fit_info,
        "grown_info": grown_models[-1].fit_info,
        "J_adam": objective(adam),
        "J_lbfgs": objective(MatrixVariateGP(2, 1).fit(*data)),
    }


def against(rev: str, data: tuple[torch.Tensor, ...], repeats: int) -> tuple[float, float]:
    """Best wall time of a cold fit on `data` by the code at commit `rev` (BEFORE_MODEL) and by the working tree
    (the defaults), each in a fresh subprocess with this process's environment."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        torch.save(data, tmp / "data.pt")
        (tmp / "before").mkdir()
        archive = subprocess.run(
            ["git", "archive", rev, "safelearn"], cwd=ROOT, capture_output=True, check=True
        )
        subprocess.run(["tar", "-x", "-C", str(tmp / "before")], input=archive.stdout, check=True)

        def seconds(cwd: Path, model: str) -> float:  # `python -c` imports safelearn from cwd first
            timer = [sys.executable, "-c", TIMER.format(model=model), str(tmp / "data.pt"), str(repeats)]
            out = subprocess.run(timer, cwd=cwd, capture_output=True, text=True, check=True)
            return float(out.stdout.split()[-1])

        return seconds(tmp / "before", BEFORE_MODEL), seconds(ROOT, "MatrixVariateGP(2, 1)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="k = 100 and 500 on Mountain Car, one repeat")
    parser.add_argument(
        "--against",
        nargs="?",
        const=BEFORE,
        metavar="REV",
        help=f"also time the fit at REV (default {BEFORE})",
    )
    args = parser.parse_args(argv)
    cases = [("Mountain Car", car_data, 100), ("Mountain Car", car_data, 500)]
    if not args.quick:
        cases.append(("pendulum", pendulum_data, 500))
    repeats = 1 if args.quick else 3
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64; noise-free Euler transitions"
    )
    print(f"load average at start: {os.getloadavg()[0]:.2f} (timings on a shared machine vary with it)")
    gen = torch.Generator().manual_seed(0)
    MatrixVariateGP(2, 1).fit(*car_data(30, gen))  # warm-up (gpytorch, autograd)
    rows, ratio_500 = [], math.nan
    for system, make, k in cases:
        r = measure(make(k, gen), repeats)
        cold, same, grown = r["cold_info"], r["same_info"], r["grown_info"]
        if system == "Mountain Car" and k == 500:
            ratio_500 = r["adam"] / r["cold"]
        rows.append(
            [
                system,
                k,
                f"{r['adam']:.2f}",
                f"{r['cold']:.3f} ({cold.iterations} it, {cold.evaluations} ev)",
                f"{r['adam'] / r['cold']:.1f}x",
                f"{r['same']:.3f} ({same.iterations} it)",
                f"{r['adam'] / r['same']:.0f}x",
                f"{r['grown']:.3f} ({grown.iterations} it)",
                f"{r['adam'] / r['grown']:.0f}x",
                f"{r['J_adam']:.4f} / {r['J_lbfgs']:.4f}",
            ]
        )
    headers = [
        "system",
        "k",
        "adam 200 s",
        "lbfgs cold s",
        "cold vs adam",
        "warm, same data s",
        "vs adam",
        "warm, +20% data s",
        "vs adam",
        "J adam / lbfgs",
    ]
    print(f"\nGP fit, best of {repeats}, one process:")
    print(tabulate(rows, headers=headers, disable_numparse=True))
    verdict = "meets" if ratio_500 >= TARGET else "MISSES"
    print(
        f"cold fit at k = 500 (Mountain Car): {ratio_500:.1f}x the 200 Adam steps, {verdict} the target {TARGET:g}x"
    )
    if args.against:
        before, now = against(args.against, car_data(500, torch.Generator().manual_seed(1)), repeats)
        verdict = "meets" if before / now >= TARGET else "MISSES"
        print(
            f"cold fit at k = 500 (Mountain Car), fresh subprocesses: {args.against} {before:.3f} s, this tree "
            f"{now:.3f} s: {before / now:.1f}x, {verdict} the target {TARGET:g}x"
        )
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
