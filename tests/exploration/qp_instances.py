"""Random CBF-QP (3.17) instances with known answers, shared by the tests of the filter and its solvers.

The reference is a dense grid over the action box [-1, 1]^m: the admitted grid point nearest u_ref bounds the
optimum from above; the smallest grid value of c(u) = κ‖Lᵀū‖ + ζ − cᵀū bounds the fallback. Instances are
c (1+m,), L (1+m, 1+m), ζ and u_ref (m,) for m = 1, 2, 3 (the m = 3 grid is coarse: 41 points an axis).
"""

import numpy as np

KAPPA = 3.0  # safety.confidence_factor(0.9), Cantelli
ZETA = 0.1
MARGIN = 1e-6
LOW = {m: np.full(m, -1.0) for m in (1, 2, 3)}
HIGH = {m: np.full(m, 1.0) for m in (1, 2, 3)}


def grid(m: int) -> np.ndarray:
    """Dense grid of the box [-1, 1]^m, corners included: (N, m)."""
    axis = np.linspace(-1.0, 1.0, {1: 40001, 2: 401, 3: 41}[m])
    return np.stack(np.meshgrid(*[axis] * m, indexing="ij"), -1).reshape(-1, m)


GRIDS = {m: grid(m) for m in (1, 2, 3)}


def cone(c: np.ndarray, L: np.ndarray, kappa: float, zeta: float, U: np.ndarray) -> np.ndarray:
    """c(u) = κ‖Lᵀū‖ + ζ − cᵀū for actions U (N, m): (N,)."""
    ubar = np.concatenate([np.ones((U.shape[0], 1)), U], axis=1)
    v = np.einsum("ni,ij->nj", ubar, L)  # ūᵀL (einsum: BLAS threads are slow for this skinny product)
    return kappa * np.sqrt((v * v).sum(1)) + zeta - np.einsum("ni,i->n", ubar, c)


def instance(rng: np.random.Generator, m: int, kind: str) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """A random (c, L, ζ = ZETA, u_ref) whose u_ref is not admitted.

    kind "feasible": the admitted set is a sizeable part of the box; "sliver": c is minimised at a box
    corner and the admitted set is a sliver of width ~1e-4 there; "infeasible": min_box c > 0.
    """
    while True:
        L = rng.normal(size=(1 + m, 1 + m)) * rng.choice([0.0, 0.05, 0.3])
        if kind == "sliver":
            c = np.concatenate(
                [[rng.normal()], rng.choice([-1.0, 1.0], size=m) * rng.uniform(1.0, 2.0, size=m)]
            )
            L = 0.05 * L
        else:
            c = rng.normal(size=1 + m)
        slack = {"feasible": rng.uniform(0.05, 0.5), "sliver": 1e-4, "infeasible": -rng.uniform(0.01, 0.3)}[
            kind
        ]
        c[0] += cone(c, L, KAPPA, ZETA, GRIDS[m]).min() + slack  # now min over the grid of c(u) = -slack
        zeta = ZETA
        u_ref = rng.uniform(-1.0, 1.0, size=m)
        if cone(c, L, KAPPA, zeta, u_ref[None])[0] > -MARGIN:
            return c, L, zeta, u_ref


def values(c: np.ndarray, L: np.ndarray, kappa: float, zeta: float, U: np.ndarray) -> np.ndarray:
    """c_j(u) of J cones, c (J, 1+m), L (J, 1+m, 1+m), at actions U (N, m): (J, N)."""
    return np.stack([cone(c[j], L[j], kappa, zeta, U) for j in range(c.shape[0])])


def cone_set(
    rng: np.random.Generator, m: int, cones: int, kind: str
) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """A random (c (J, 1+m), L (J, 1+m, 1+m), ζ = ZETA, u_ref (m,)) of J cones whose u_ref is not admitted.

    kind "feasible": min over the grid of max_j c_j is -slack, slack in [0.05, 0.5] (the joint admitted set is
    sizeable); "infeasible": it is +slack, slack in [0.01, 0.3]; "each": every cone alone admits a sizeable set
    (its own grid minimum is -slack) and their intersection may be empty.
    """
    while True:
        c = rng.normal(size=(cones, 1 + m))
        L = rng.normal(size=(cones, 1 + m, 1 + m)) * rng.choice([0.0, 0.05, 0.3], size=(cones, 1, 1))
        grid_values = values(c, L, KAPPA, ZETA, GRIDS[m])  # (J, N)
        if kind == "each":
            c[:, 0] += grid_values.min(1) + rng.uniform(0.05, 0.5, size=cones)
        else:
            slack = rng.uniform(0.05, 0.5) if kind == "feasible" else -rng.uniform(0.01, 0.3)
            c[:, 0] += grid_values.max(0).min() + slack
        u_ref = rng.uniform(-1.0, 1.0, size=m)
        if values(c, L, KAPPA, ZETA, u_ref[None]).max() > -MARGIN:
            return c, L, ZETA, u_ref
