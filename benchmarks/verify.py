"""Throughput of the batched chance-constraint verification against a per-pair loop and against Monte Carlo.

For k = 50, 200, 500 pendulum transitions (PendulumEnv, uniform states and torques, ẋ with 1% noise), a
MatrixVariateGP is fitted (the constructor defaults: L-BFGS to convergence) and timed. Then, in the same process:

- batched: one `safety.verify` call on B state-action pairs (distinct states, relative degree 2, the
  pendulum's angular-sector barrier), pairs per second (best of 3);
- loop: `verify` called on one pair at a time;
- Monte Carlo: the same moments estimated from joint posterior samples of F at x and x ± ε e_d (p by central
  differences, the definition of CBC⁽²⁾), vectorised over pairs, with the number of samples that gives ~2%
  accuracy: the smallest N (of a grid) at which the RMS relative error of the MC variance, over repeats and
  pairs (90th percentile over pairs), is <= 2% (the mean is then within ~1%σ).

Also printed: a breakdown of the batched call (model.jet, the form algebra + eigh, the evaluation of (3.7)).

Run: python -m benchmarks.verify [--quick]      (or python benchmarks/verify.py)
Targets (2 cores): >= 1e5 pairs/s at k = 200, >= 100x the MC estimate, fit at k = 500 < 2 s.
"""

import argparse
import math
import os
import time
from collections.abc import Callable
from typing import NamedTuple

import torch
from tabulate import tabulate

from safelearn import safety
from safelearn.barriers import Barrier
from safelearn.chance import ChanceConstraint
from safelearn.envs import PendulumEnv
from safelearn.models.mvgp import MatrixVariateGP

DT = torch.float64
CONSTRAINT = ChanceConstraint(0.95, 0.1)  # p, ζ


def pendulum_data(env: PendulumEnv, k: int, gen: torch.Generator) -> tuple[torch.Tensor, ...]:
    """k transitions: θ ~ U(0.4, 2π − 0.4), ω ~ U(−3, 3), u ~ U(±u_max), ẋ = F(x)ū + 1% noise."""
    X = torch.rand(k, 2, generator=gen, dtype=DT) * torch.tensor([2 * math.pi - 0.8, 6.0], dtype=DT)
    X = X + torch.tensor([0.4, -3.0], dtype=DT)
    U = (2 * torch.rand(k, 1, generator=gen, dtype=DT) - 1) * env.u_max
    Xdot = env.xdot(X, U)
    Xdot = Xdot + 0.01 * Xdot.abs().mean(0) * torch.randn(k, 2, generator=gen, dtype=DT)
    return X, U, Xdot


def best_time(fn: Callable[[], object], repeats: int = 3) -> float:
    """Best wall time of `repeats` calls, seconds (the best, as the machine is shared and its load varies)."""
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def timed_fit(
    X: torch.Tensor, U: torch.Tensor, Xdot: torch.Tensor, repeats: int = 3
) -> tuple[float, MatrixVariateGP]:
    """Best wall time of `repeats` fresh fits with the MatrixVariateGP defaults, and the last model."""
    best, model = math.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        model = MatrixVariateGP(n=2, m=1).fit(X, U, Xdot)
        best = min(best, time.perf_counter() - start)
    return best, model


def mc_moments(
    model: MatrixVariateGP,
    barrier: Barrier,
    x: torch.Tensor,
    u: torch.Tensor,
    n_samples: int,
    gen: torch.Generator,
    chunk: int = 32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """MC mean and variance of CBC⁽²⁾(x_i, u_i), (b,) each, from joint samples at x_i and x_i ± ε e_d."""
    n, c = model.n, model.m + 1
    eps = 1e-4 * model.lengthscale
    offsets = torch.cat([torch.zeros(1, n, dtype=DT), torch.diag(eps), -torch.diag(eps)])  # (P, n)
    P = offsets.shape[0]
    k1, k2 = barrier.k_alpha
    means, variances = [], []
    for xs, us in zip(torch.split(x, chunk), torch.split(u, chunk), strict=True):
        b = xs.shape[0]
        pts = (xs[:, None, :] + offsets).reshape(b * P, n)
        post = model.posterior(pts)
        cross = model.cross_covariance(pts, pts).reshape(b, P, b, P, c, c)
        cross = cross.diagonal(dim1=0, dim2=2).permute(4, 0, 1, 2, 3)  # (b, P, P, c, c) same-pair blocks
        D = P * c * n
        Sigma = torch.einsum("bpqjk,il->bpjiqkl", cross, post.A).reshape(b, D, D)
        scale = Sigma.diagonal(dim1=1, dim2=2).clamp_min(1e-300).sqrt()  # eigh of the correlation matrix
        lam, vec = torch.linalg.eigh(0.5 * (Sigma + Sigma.mT) / (scale[:, :, None] * scale[:, None, :]))
        L = scale[:, :, None] * vec * lam.clamp_min(0.0).sqrt()[:, None, :]
        mu = post.M.reshape(b, P, n, c).transpose(2, 3).reshape(b, 1, D)
        z = torch.randn(b, n_samples, D, generator=gen, dtype=DT)
        F = (mu + z @ L.mT).reshape(b, n_samples, P, c, n)  # F[..., point, column, row]
        pts = pts.reshape(b, P, n)
        a, h = barrier.grad(pts.reshape(-1, n)).reshape(b, 1, P, n), barrier.h(xs)
        lfh = (a * F[:, :, :, 0, :]).sum(-1)  # (b, N, P)
        grad_lfh = (lfh[:, :, 1 : 1 + n] - lfh[:, :, 1 + n :]) / (2 * eps)  # (b, N, n)
        ubar = torch.cat([torch.ones(b, 1, dtype=DT), us], 1)
        q = torch.einsum("bsjn,bj->bsn", F[:, :, 0], ubar)  # F(x)ū
        cbc = (grad_lfh * q).sum(-1) + k1 * h[:, None] + k2 * lfh[:, :, 0]
        means.append(cbc.mean(1))
        variances.append(cbc.var(1))
    return torch.cat(means), torch.cat(variances)


def samples_for_two_percent(
    model: MatrixVariateGP, barrier: Barrier, x: torch.Tensor, u: torch.Tensor, grid: list[int], repeats: int
) -> tuple[int, list[list[object]]]:
    """Smallest N in `grid` whose RMS relative variance error (90th percentile over pairs) is <= 2%."""
    mean, var = safety.cbc_moments(model, barrier, x, u)
    gen = torch.Generator().manual_seed(7)
    rows, chosen = [], grid[-1]
    for n_samples in grid:
        errs_v, errs_m = [], []
        for _ in range(repeats):
            m_mc, v_mc = mc_moments(model, barrier, x, u, n_samples, gen)
            errs_v.append(v_mc / var - 1)
            errs_m.append((m_mc - mean) / var.sqrt())
        rms_v = torch.stack(errs_v).square().mean(0).sqrt()  # (pairs,)
        rms_m = torch.stack(errs_m).square().mean(0).sqrt()
        q90 = float(torch.quantile(rms_v, 0.9))
        rows.append(
            [
                n_samples,
                f"{100 * float(rms_v.median()):.2f}",
                f"{100 * q90:.2f}",
                f"{100 * float(rms_m.max()):.2f}",
            ]
        )
        if q90 <= 0.02:
            chosen = n_samples
            break
    return chosen, rows


class _CachedJet:
    """A model whose jet is precomputed, to time the safety algebra without the GP."""

    def __init__(self, model: MatrixVariateGP, x: torch.Tensor) -> None:
        self.n, self.m, self._jet = model.n, model.m, model.jet(x)

    def jet(self, x: torch.Tensor) -> object:
        return self._jet


def breakdown(
    model: MatrixVariateGP, barrier: Barrier, x: torch.Tensor, u: torch.Tensor
) -> list[list[object]]:
    """Wall time of the parts of one batched verify call (ms per 1e5 pairs, best of 5)."""
    scale = 1e5 / x.shape[0]
    cached = _CachedJet(model, x)
    form = safety.cbc_form(model, barrier, x)
    parts = {
        "model.jet (mvgp.py)": best_time(lambda: model.jet(x), 5),
        "barrier + form algebra + eigh (safety.py)": best_time(
            lambda: safety.cbc_form(cached, barrier, x), 5
        ),
        "(eigh, PSD projection: included above)": best_time(lambda: torch.linalg.eigh(form.Q), 5),
        "evaluate (3.7) (safety.py)": best_time(
            lambda: safety.chance_constraint(form, u, CONSTRAINT.p, CONSTRAINT.zeta), 5
        ),
        "verify total": best_time(lambda: CONSTRAINT.verify(model, barrier, x, u), 5),
    }
    names = ["model.jet (mvgp.py)", "barrier + form algebra + eigh (safety.py)", "evaluate (3.7) (safety.py)"]
    total = sum(parts[name] for name in names)  # the parts are timed separately; shares are of their sum
    return [[name, f"{1e3 * t * scale:.0f}", f"{100 * t / total:.0f}%"] for name, t in parts.items()]


class Sizes(NamedTuple):
    batch: int  # pairs in the batched call
    loop: int  # pairs verified one at a time
    mc: int  # pairs estimated by Monte Carlo
    grid: list[int]  # candidate MC sample sizes
    repeats: int  # MC repeats per sample size


def measure(
    env: PendulumEnv, model: MatrixVariateGP, sizes: Sizes, n_mc_samples: int, gen: torch.Generator
) -> dict[str, float]:
    """Pairs per second of the batched call, the per-pair loop, one state × many actions and MC."""
    barrier = env.barriers[0]
    x = pendulum_data(env, sizes.batch, gen)[0]
    u = (2 * torch.rand(sizes.batch, 1, generator=gen, dtype=DT) - 1) * env.u_max
    CONSTRAINT.verify(model, barrier, x[:100], u[:100])  # warm-up
    t_batch = best_time(lambda: CONSTRAINT.verify(model, barrier, x, u))
    t_one_state = best_time(lambda: CONSTRAINT.verify(model, barrier, x[0], u))
    res = CONSTRAINT.verify(model, barrier, x, u)

    def loop() -> None:
        for i in range(sizes.loop):
            CONSTRAINT.verify(model, barrier, x[i : i + 1], u[i : i + 1])

    t_loop = best_time(loop)
    t_mc = best_time(lambda: mc_moments(model, barrier, x[: sizes.mc], u[: sizes.mc], n_mc_samples, gen))
    return {
        "batched": sizes.batch / t_batch,
        "one_state": sizes.batch / t_one_state,
        "loop": sizes.loop / t_loop,
        "mc": sizes.mc / t_mc,
        "admitted": float(res.admit.double().mean()),
        "failed": res.n_failed,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="a seconds-long run with small sizes")
    args = parser.parse_args(argv)
    if args.quick:
        ks, sizes = [50, 200], Sizes(batch=10_000, loop=30, mc=8, grid=[1000, 4000, 16000], repeats=4)
    else:
        grid = [1000, 2000, 4000, 8000, 16000, 32000, 64000]
        ks, sizes = [50, 200, 500], Sizes(batch=100_000, loop=200, mc=32, grid=grid, repeats=16)
    torch.manual_seed(0)
    env = PendulumEnv()
    gen = torch.Generator().manual_seed(0)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64; pendulum, relative degree 2"
    )
    print(f"load average at start: {os.getloadavg()[0]:.2f} (timings on a shared machine vary with it)")
    MatrixVariateGP(n=2, m=1, iterations=5).fit(*pendulum_data(env, 20, gen))  # warm-up (gpytorch, autograd)

    models, fit_rows = {}, []
    for k in ks:
        data = pendulum_data(env, k, gen)
        fit_s, models[k] = timed_fit(*data)
        fit_rows.append(
            [k, f"{fit_s:.2f}", models[k].fit_info.iterations, f"{models[k].fit_info.mll_final:.3f}"]
        )

    k_mc = 200 if 200 in models else ks[0]
    x_mc = pendulum_data(env, 16, gen)[0]
    u_mc = (2 * torch.rand(16, 1, generator=gen, dtype=DT) - 1) * env.u_max
    n_needed, mc_rows = samples_for_two_percent(
        models[k_mc], env.barriers[0], x_mc, u_mc, sizes.grid, sizes.repeats
    )

    rows = []
    for k in ks:
        r = measure(env, models[k], sizes, n_needed, gen)
        rows.append(
            [
                k,
                f"{r['batched']:,.0f}",
                f"{r['one_state']:,.0f}",
                f"{r['loop']:,.0f}",
                f"{r['mc']:,.1f}",
                f"{r['batched'] / r['loop']:,.0f}x",
                f"{r['batched'] / r['mc']:,.0f}x",
                f"{100 * r['admitted']:.0f}%",
                r["failed"],
            ]
        )
    x = pendulum_data(env, sizes.batch, gen)[0]
    u = (2 * torch.rand(sizes.batch, 1, generator=gen, dtype=DT) - 1) * env.u_max
    profile = breakdown(models[k_mc], env.barriers[0], x, u)

    print(f"\nMonte-Carlo sample size for ~2% accuracy (16 pairs, k = {k_mc}, {sizes.repeats} repeats):")
    headers = ["N samples", "RMS rel. var error: median %", "90th pct %", "max RMS mean error, % of σ"]
    print(tabulate(mc_rows, headers=headers))
    print(f"-> N = {n_needed}")
    print(
        f"\nPairs per second: batched = one verify call on {sizes.batch:,} distinct states; one state = as "
        f"many actions at one state;\nloop = verify on one pair at a time ({sizes.loop} pairs); "
        f"MC = vectorised Monte Carlo at N = {n_needed} ({sizes.mc} pairs)."
    )
    headers = ["k", "batched", "one state", "loop", "MC", "batched/loop", "batched/MC", "admitted", "failed"]
    print(tabulate(rows, headers=headers))
    print("\nGP fit time (MatrixVariateGP defaults, best of 3 fresh fits):")
    print(tabulate(fit_rows, headers=["k", "fit seconds", "iterations", "mll / (kn)"]))
    print(f"\nBreakdown of one batched verify at k = {k_mc} (batch {sizes.batch:,}):")
    print(tabulate(profile, headers=["part", "ms per 1e5 pairs", "share of the three parts"]))
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
