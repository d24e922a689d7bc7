"""Wall time of one iteration of each experiment, as a ratio to a baseline computed in the same process.

An experiment's run is composed from its file as run.py would (`experiments.app.config.check_command_line`),
built (`experiments.app.runner.build`) and its task run to the end into an in-memory tracker; only the task is
timed. One iteration is the difference of two runs that differ by it (the set-up, the seed data's fit and the
initial evaluation cancel):

    exp1 pair verification   +experiment=exp1 zeta=0.1: one row of Table 4.3 (fit on the seed data, verify the pairs)
    exploration episode      +experiment=exp1_episodic explorer=qp_filter, episodes 2 - 1
    model-free iteration     +experiment=exp2 (actor-critic on the true system), episodes 2 - 1
    model-based iteration    +experiment=exp3 (actor-critic on GP rollouts), episodes 2 - 1
    CMA-ES generation        +experiment=exp3_cma episodes=1, (generations 3 - 1) / 2

Baseline: the fit that dominated an iteration before issue 17, 200 Adam steps of a fresh MatrixVariateGP at
k = 500 Mountain Car transitions (benchmarks.gp_fit), timed in the same process, so a ratio does not depend on
the machine's speed or load as a wall time does ("0.8x" = an iteration costs 0.8 such fits).

Usage: python -m benchmarks.iterations [--quick]     (--quick: one repeat instead of the best of two)
"""

import argparse
import math
import os
import time
from typing import NamedTuple

os.environ.setdefault("TQDM_DISABLE", "1")  # the tasks' progress bars (tqdm reads it on import)

import torch
from tabulate import tabulate

from benchmarks.gp_fit import best_of, car_data
from experiments.app import runner
from experiments.app.config import check_command_line
from experiments.app.tracking import MemoryTracker
from safelearn.models.mvgp import MatrixVariateGP


class Case(NamedTuple):
    """One iteration: (run b - run a) / count; a run with no `a` is one iteration by itself."""

    name: str
    b: list[str]
    a: list[str] | None = None
    count: int = 1


CASES = [
    Case("exp1 pair verification", ["+experiment=exp1", "zeta=0.1"]),
    Case(
        "exploration episode",
        ["+experiment=exp1_episodic", "explorer=qp_filter", "episodes=2"],
        ["+experiment=exp1_episodic", "explorer=qp_filter", "episodes=1"],
    ),
    Case("model-free iteration", ["+experiment=exp2", "episodes=2"], ["+experiment=exp2", "episodes=1"]),
    Case("model-based iteration", ["+experiment=exp3", "episodes=2"], ["+experiment=exp3", "episodes=1"]),
    Case(
        "CMA-ES generation",
        ["+experiment=exp3_cma", "episodes=1", "optimizer.generations=3"],
        ["+experiment=exp3_cma", "episodes=1", "optimizer.generations=1"],
        count=2,
    ),
]


def task_seconds(overrides: list[str], repeats: int) -> float:
    """Best wall time of the task of the run `overrides` describe, each repeat on freshly built objects."""
    (cfg,) = check_command_line(overrides)
    best = math.inf
    for _ in range(repeats):
        ctx, task = runner.build(cfg), runner.build_task(cfg.task)
        start = time.perf_counter()
        task(ctx, MemoryTracker())
        best = min(best, time.perf_counter() - start)
    return best


def baseline_seconds(repeats: int) -> float:
    """Best wall time of 200 Adam steps of a fresh MatrixVariateGP at k = 500 (the pre-issue-17 fit)."""
    data = car_data(500, torch.Generator().manual_seed(0))

    def adam() -> MatrixVariateGP:
        return MatrixVariateGP(2, 1, iterations=200, optimizer="adam", lr=0.1, warm_start=False).fit(*data)

    return best_of(repeats, adam)[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--quick", action="store_true", help="one repeat of every run instead of the best of 2"
    )
    args = parser.parse_args(argv)
    repeats = 1 if args.quick else 2
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); load {os.getloadavg()[0]:.2f}")
    MatrixVariateGP(2, 1).fit(*car_data(30, torch.Generator().manual_seed(1)))  # warm-up (gpytorch, autograd)
    base = baseline_seconds(repeats)
    rows = []
    for case in CASES:
        b = task_seconds(case.b, repeats)
        a = task_seconds(case.a, repeats) if case.a else 0.0
        seconds = (b - a) / case.count
        rows.append([case.name, f"{seconds:.2f}", f"{seconds / base:.2f}x", " ".join(case.b[1:])])
    print(
        f"\nOne iteration per experiment, best of {repeats}; baseline: 200 Adam steps at k = 500, {base:.2f} s"
    )
    print(tabulate(rows, headers=["iteration", "s", "vs baseline", "run"], disable_numparse=True))
    print(f"load average at the end: {os.getloadavg()[0]:.2f} (differences of runs are noisy under load)")


if __name__ == "__main__":
    main()
