"""Speed of the per-step inner loops of Experiments 2-3, each against the code it replaced, in one process.

    actor-critic update   `ActorCritic.update_on_features` (closed-form gradients of (2.47)/(2.49) in numpy,
                          torch's functional fused Adam) against the autograd step it replaced (the same losses,
                          backward, torch's Adam), on the 400 RBF features with a batch of 32 (a model-based
                          step) and of 1 (a true-system step)
    one-state CBC form    `safety.cbc_form` at one state of a GP on k = 500 points, the triangular solve with L
                          against the GEMM with the cached H (`posterior._SMALL` = 0)
    GP condition          `MatrixVariateGP.condition` (max_points = 500) on 100 rows appended to 9 900: the
                          incremental selection against a selection among all rows (``incremental=False``)

Best of `repeats` timings of `calls` calls each; the ratio is old / new (> 1: faster).

Usage: python -m benchmarks.inner_loops [--quick]
"""

import argparse
import os
import time
from collections.abc import Callable

import torch
from tabulate import tabulate

from safelearn.agents import ActorCritic, GaussianActor, LinearCritic, RBFFeatures
from safelearn.envs import MountainCarEnv
from safelearn.models import posterior
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.safety import cbc_form

DT = torch.float64


def best(fn: Callable[[], object], calls: int, repeats: int) -> float:
    """Best wall time per call over `repeats` runs of `calls` calls, in ms."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls * 1e3)
    return min(times)


def autograd_step(agent: ActorCritic, phi: torch.Tensor, phi_next: torch.Tensor, batch: tuple) -> None:
    """The replaced update: ½·mean δ² and −mean δ·log π(u|x) by autograd, torch's single-tensor Adam."""
    u, reward, terminal, optimizers = batch
    with torch.no_grad():
        v_next = agent.critic.value(phi_next)
    td = reward + agent.gamma * (~terminal).to(DT) * v_next - agent.critic.value(phi)
    optimizers[1].zero_grad()
    (0.5 * td.pow(2).mean()).backward()
    optimizers[1].step()
    log_prob = agent.actor.distribution(None, phi).log_prob(u).sum(-1)
    optimizers[0].zero_grad()
    (-(td.detach() * log_prob).mean()).backward()
    optimizers[0].step()


def update_row(agent: ActorCritic, optimizers: tuple, b: int, calls: int, repeats: int) -> list:
    """Both updates on one batch of b transitions."""
    gen, features = torch.Generator().manual_seed(b), agent.critic.features
    x, x_next = (torch.rand(b, 2, generator=gen, dtype=DT) for _ in range(2))
    u, reward, c = (torch.randn(b, generator=gen, dtype=DT) for _ in range(3))
    u, phi, phi_next, terminal = u[:, None], features(x), features(x_next), torch.zeros(b, dtype=torch.bool)
    new = best(
        lambda: agent.update_on_features(phi, phi_next, x, u, reward, terminal, c, 0.0), calls, repeats
    )
    old = best(lambda: autograd_step(agent, phi, phi_next, (u, reward, terminal, optimizers)), calls, repeats)
    return [f"actor-critic update, batch {b}", old, new, old / new]


def update_rows(calls: int, repeats: int) -> list[list]:
    gen = torch.Generator().manual_seed(0)
    features = RBFFeatures().fit(torch.rand(1000, 2, generator=gen, dtype=DT))
    agent = ActorCritic(GaussianActor(features, seed=1), LinearCritic(features, seed=2), 1e-3, 1e-2)
    optimizers = tuple(torch.optim.Adam(net.parameters(), lr=1e-3) for net in (agent.actor, agent.critic))
    return [update_row(agent, optimizers, b, calls, repeats) for b in (32, 1)]


def form_row(calls: int, repeats: int) -> list:
    env, gen = MountainCarEnv(), torch.Generator().manual_seed(0)
    X = torch.tensor([-1.1, -0.06], dtype=DT) + torch.tensor([1.1, 0.12], dtype=DT) * torch.rand(
        500, 2, generator=gen, dtype=DT
    )
    U = 2 * torch.rand(500, 1, generator=gen, dtype=DT) - 1
    model = MatrixVariateGP(n=2, m=1).condition(X, U, env.xdot(X, U))
    x = X[:1] + 0.01
    new = best(lambda: cbc_form(model, env.barriers[0], x), calls, repeats)
    small, posterior._SMALL = posterior._SMALL, 0
    try:
        old = best(lambda: cbc_form(model, env.barriers[0], x), calls, repeats)
    finally:
        posterior._SMALL = small
    return ["one-state CBC form, k = 500", old, new, old / new]


def condition_row(repeats: int) -> list:
    """Best time of the condition on the grown data, each after an untimed condition on the last data given."""
    env, gen = MountainCarEnv(), torch.Generator().manual_seed(0)
    X = torch.tensor([-1.1, -0.06], dtype=DT) + torch.tensor([1.1, 0.12], dtype=DT) * torch.rand(
        10_000, 2, generator=gen, dtype=DT
    )
    U = 2 * torch.rand(10_000, 1, generator=gen, dtype=DT) - 1
    Xdot = env.xdot(X, U)
    times = []
    for incremental in (False, True):
        model, runs = MatrixVariateGP(n=2, m=1, max_points=500, incremental=incremental), []
        for _ in range(repeats):
            model.condition(X[:9_900], U[:9_900], Xdot[:9_900])
            start = time.perf_counter()
            model.condition(X, U, Xdot)
            runs.append((time.perf_counter() - start) * 1e3)
        times.append(min(runs))
    return ["GP condition on 100 appended rows, k = 10 000", times[0], times[1], times[0] / times[1]]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer calls and repeats")
    args = parser.parse_args()
    calls, repeats = (50, 2) if args.quick else (300, 5)
    rows = [*update_rows(calls, repeats), form_row(calls, repeats), condition_row(repeats)]
    headers = ["inner loop", "old ms/call", "new ms/call", "old / new"]
    print(tabulate(rows, headers=headers, floatfmt=".3f"))
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
