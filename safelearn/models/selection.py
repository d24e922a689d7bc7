"""Which transitions a capped GP keeps (``MatrixVariateGP(max_points=N, selection=...)``).

- ``"variance"`` (default): greedy information selection, `greedy_variance_indices`: each step keeps the
  transition whose observation has the largest posterior variance given those kept so far, which greedily
  maximises log det K_S, the information the kept data carry about F. Seed data in a region the newer data do
  not cover are kept, so the posterior there does not collapse when the cap is reached.
- ``"newest"``: the last N rows (the most recent transitions).

Between refits the data only grow (the exploration loop appends its transitions), and `appended_rows` makes the
selection incremental: among the rows kept so far and the appended ones, so its cost stays O(N²·(N + new)).

Greedy by variance: the point whose observation ẋ has the largest posterior variance given the points kept
so far, d_p = K_pp − K_pS K_SS⁻¹ K_Sp. Each pick adds log d_p to log det K_S, so this is the greedy maximiser
of the information the kept data carry about F. It is a pivoted Cholesky of K built one column
K[:, p] = κ(X, x_p)∘(ŪB̄ū_p) + σ²e_p at a time: O(N²·k) time, O(N·k) memory, K never formed; ties go to the
lowest index.
"""

import math

import numpy as np
import torch
from torch import Tensor

SELECTIONS = ("variance", "newest")


def kept_rows(
    X: Tensor, U: Tensor, size: int | None, rule: tuple[str, Tensor, Tensor, float], candidates: Tensor | None
) -> Tensor:
    """Ascending indices of at most ``size`` (None: all) rows of X (k, n), U (k, m) among ``candidates``
    (ascending row indices; None: all rows), by ``rule`` = (selection, ℓ, B̄, σ²): "newest" keeps the last
    ones, "variance" the greedy choice of `greedy_variance_indices` under those hyperparameters."""
    rows = torch.arange(X.shape[0]) if candidates is None else candidates
    k = rows.numel()
    if size is None or k <= size:
        return rows
    selection, lengthscale, Bbar, noise = rule
    if selection == "newest":
        return rows[k - size :]
    Ubar = torch.cat([torch.ones_like(U[rows, :1]), U[rows]], dim=1)
    return rows[greedy_variance_indices(X[rows], Ubar, lengthscale, Bbar, noise, size)]


def appended_rows(
    given: tuple[Tensor, ...] | None, kept: Tensor, data: tuple[Tensor, Tensor, Tensor]
) -> Tensor | None:
    """The candidates of an incremental selection: the ``kept`` rows of the last data ``given`` (X, U, Xdot)
    and the rows appended to it, if ``data`` extends it; None (select among all rows) otherwise."""
    if given is None:
        return None
    k, total = given[0].shape[0], data[0].shape[0]
    if total < k or not all(torch.equal(new[:k], old) for new, old in zip(data, given, strict=True)):
        return None
    return torch.cat([kept, torch.arange(k, total)])


@torch.no_grad()
def greedy_variance_indices(
    X: Tensor, Ubar: Tensor, lengthscale: Tensor, Bbar: Tensor, noise: float, size: int
) -> Tensor:
    """Ascending indices of `size` rows of X (k, n), Ū (k, 1+m) chosen greedily by posterior variance.

    Pivoted Cholesky of K = κ(X, X)∘(ŪB̄Ūᵀ) + σ²I with diagonal pivoting: step j picks p = argmax d, where
    d_i = K_ii − K_iS K_SS⁻¹ K_Si (>= σ²) is the variance of observation i given the chosen set S, builds
    the factor column l = (K[:, p] − L_S L_S[p]ᵀ)/√d_p from K[:, p] = κ(X, x_p)∘(ŪB̄ū_p) + σ²e_p and
    updates d −= l² (the chosen entries are masked out, so the pivot's own entry l_p is never needed).
    O(size²·k) time, O(size·k) memory; ties go to the lowest index (deterministic). The size steps run in
    numpy, whose per-call cost on these short vectors is a fraction of torch's.
    """
    Xs = (X / lengthscale).numpy()
    Ub = Ubar.numpy()
    W = Ub @ Bbar.numpy()  # (k, 1+m)
    half_sq = 0.5 * np.einsum("ij,ij->i", Xs, Xs)
    d = (W * Ub).sum(1) + noise  # (k,) K_ii, κ(x, x) = 1
    k = Xs.shape[0]
    factor = np.zeros((size, k))  # row j: column j of the pivoted factor
    chosen = np.empty(size, dtype=np.int64)
    taken = np.zeros(k, dtype=bool)
    for j in range(size):
        p = int(np.argmax(d))
        chosen[j], taken[p] = p, True
        log_k = Xs @ Xs[p] - half_sq[p] - half_sq  # as `kernel.rbf`: −½‖x_i − x_p‖²/ℓ², at most 0
        col = np.exp(np.minimum(log_k, 0.0, out=log_k), out=log_k) * (W @ Ub[p])  # K[:, p] off the diagonal
        col -= factor[:j, p] @ factor[:j]
        col /= math.sqrt(d[p])
        factor[j] = col
        d -= col * col
        np.maximum(d, noise, out=d)  # d >= σ² in exact arithmetic
        d[taken] = -np.inf
    return torch.from_numpy(np.sort(chosen))
