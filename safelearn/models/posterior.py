"""The matrix variate GP conditioned on data at fixed hyperparameters: its batched posterior (thesis 2.6).

With κ(x, x') = exp(−½(x−x')ᵀΛ⁻¹(x−x')), y_i = ẋ_i − M0(x_i)ū_i the rows of Y (k×n) and Ū (k×(1+m)):

    K = [κ(x_i, x_j)·ū_iᵀB̄ū_j] + σ²I                     (k×k, never kn×kn)
    C(x) = diag(κ(x, x_1..k))·Ū·B̄                         (k×(1+m))
    M_k(x) = M0(x) + YᵀK⁻¹C(x)                            (2.37)
    B_k(x, x') = κ(x, x')B̄ − C(x)ᵀK⁻¹C(x')                (2.37)-(2.38)

and the derivatives of DESIGN §2.3 (`ConditionedGP.jet`). Without data the posterior is the prior (M = M0,
B = B̄, g = 0, beta12 = B̄₀₀Λ⁻¹, G = 0). Every cache (L⁻¹ in GEMM-ready blocks, K⁻¹Y) is built once, in the
constructor; a batched call costs one (b×k)·(k×(1+m+n)k) GEMM, chunked to bound memory (for a few states, one
triangular solve with L, which does not read the cache).
"""

from collections.abc import Callable, Iterator

import torch
from torch import Tensor

from safelearn.errors import ArgumentError
from safelearn.models.base import DTYPE, Jet, Posterior, drift_jacobian
from safelearn.models.kernel import cholesky, gram, rbf

_BLOCK = 64  # column block of the triangular GEMM in posterior/jet
_SMALL = 16  # up to this many states, one triangular solve with L instead of the GEMM with the cached H
PriorMean = Callable[[Tensor], Tensor] | Tensor | None


def _symmetric(M: Tensor) -> Tensor:
    """½(M + Mᵀ) over the last two dimensions."""
    return 0.5 * (M + M.mT)


def prior_mean_at(prior_mean: PriorMean, x: Tensor, n: int, c: int) -> Tensor:
    """M0(x), (b, n, c), for M0 None (zero), a constant (n, c) tensor or a callable."""
    shape = (x.shape[0], n, c)
    if prior_mean is None:
        return x.new_zeros(shape)
    if isinstance(prior_mean, Tensor):
        return prior_mean.expand(shape).clone()
    out = prior_mean(x)
    if tuple(out.shape) != shape:
        raise ArgumentError(f"prior_mean(x) must have shape {shape}; got {tuple(out.shape)}")
    return out.to(DTYPE)


class ConditionedGP:
    """The posterior of F given data X (k, n), Ū (k, 1+m), Y (k, n) and hyperparameters ℓ (n,), A (n, n),
    B̄ (1+m, 1+m), σ² (module docstring); k = 0 gives the prior.

    The caches: L⁻¹ diag(w) κ(x, X) is linear in κ(x, X), so each batched quantity is one GEMM κ(x, X) @ H
    with H = [diag(w_j) L⁻ᵀ]_j (k, (c+n)·k) for w_j ∈ {ŪB̄e_j}_j ∪ {w∘X_d/ℓ_d²}_d, plus κ(x, X) @ P with
    P = [α ⊗ ŪB̄, w∘α, (w∘α) ⊗ X/ℓ²] for the mean and its Jacobian (α = K⁻¹Y, X centred).
    """

    @torch.no_grad()
    def __init__(
        self,
        X: Tensor,
        Ubar: Tensor,
        Y: Tensor,
        ell: Tensor,
        A: Tensor,
        Bbar: Tensor,
        noise: float,
        prior_mean: PriorMean = None,
        chunk_elements: int = 2**19,
    ) -> None:
        self.ell, self.A, self.Bbar, self.noise = ell.clone(), A.clone(), Bbar.clone(), float(noise)
        self.prior_mean, self.chunk_elements = prior_mean, chunk_elements
        self.n, self.c, self.k = A.shape[0], Bbar.shape[0], X.shape[0]
        n, c, k = self.n, self.c, self.k
        self.center = X.mean(0) if k else torch.zeros(n, dtype=DTYPE)
        Xc = X - self.center
        self.Xs = Xc / self.ell
        if k == 0:  # the prior: every feature block is empty
            self.H_post, self.blocks, self.L = torch.zeros(0, 0, dtype=DTYPE), [], None
            self.P = torch.zeros(0, n * c + n + n * n, dtype=DTYPE)
            return
        L = cholesky(gram(X, Ubar, self.ell, self.Bbar, self.noise)[0], "the k×k Gram matrix K")
        Linv = torch.linalg.solve_triangular(L, torch.eye(k, dtype=DTYPE), upper=False)
        alpha = torch.cholesky_solve(Y, L)  # (k, n) K⁻¹Y
        W = Ubar @ self.Bbar  # (k, c)
        w = W[:, 0]
        scales = torch.cat([W, w[:, None] * Xc / self.ell.square()], dim=1)  # (k, c + n)
        self.L, self.scales = L, scales  # V = (L⁻¹ diag(κ(x, X)) scales)ᵀ for a few states (`_column_blocks`)
        H = scales[:, :, None] * Linv.T[:, None, :]  # (k, c+n, k): H[i', j, i] = w_j[i'] (L⁻¹)[i, i']
        self.H_post = H[:, :c].reshape(k, c * k)
        # L⁻ᵀ is upper triangular: output column block [s, e) only needs κ(x, X)[:, :e] (~40% fewer flops)
        self.blocks = [
            (e, H[:e, :, s:e].reshape(e, (c + n) * (e - s)), H[:e, :c, s:e].reshape(e, c * (e - s)))
            for s, e in ((s, min(s + _BLOCK, k)) for s in range(0, k, _BLOCK))
        ]
        wa = w[:, None] * alpha  # (k, n)
        self.P = torch.cat(
            [
                (alpha[:, :, None] * W[:, None, :]).reshape(k, n * c),  # M_k − M0 = κ(x, X) @ this
                wa,
                (wa[:, :, None] * (Xc / self.ell.square())[:, None, :]).reshape(k, n * n),
            ],
            dim=1,
        )

    def posterior(self, x: Tensor) -> Posterior:
        """M_k(x) (b, n, 1+m) and B_k(x, x) (b, 1+m, 1+m), (2.37)-(2.38), for states x (b, n)."""
        n, c = self.n, self.c
        Ms, Bs = [], []
        for xb in torch.split(x, self._chunk(c)):
            kx = self._kx(xb)  # (b, k)
            gram = xb.new_zeros(len(xb), c, c)
            for V in self._column_blocks(kx, c):  # a column block of L⁻¹C(x)
                gram.baddbmm_(V, V.mT)
            Bs.append(_symmetric(self.Bbar - gram))
            Ms.append(
                prior_mean_at(self.prior_mean, xb, n, c) + (kx @ self.P[:, : n * c]).view(len(xb), n, c)
            )
        return Posterior(torch.cat(Ms), torch.cat(Bs), self.A.clone())

    def mean(self, x: Tensor) -> Tensor:
        """M_k(x) (b, n, 1+m) alone, (2.37): one (b×k)·(k×n(1+m)) product, no covariance (model rollouts)."""
        n, c = self.n, self.c
        Ms = [
            prior_mean_at(self.prior_mean, xb, n, c) + (self._kx(xb) @ self.P[:, : n * c]).view(len(xb), n, c)
            for xb in torch.split(x, self._chunk(1))
        ]
        return torch.cat(Ms) if Ms else x.new_zeros(0, n, c)

    def cross_covariance(self, x1: Tensor, x2: Tensor) -> Tensor:
        """B_k(x1_i, x2_j) = κ(x1_i, x2_j)B̄ − C(x1_i)ᵀK⁻¹C(x2_j), shape (q1, q2, 1+m, 1+m)."""
        c, k = self.c, self.k
        V1, V2 = ((self._kx(z) @ self.H_post).view(len(z), c, k) for z in (x1, x2))
        kappa = rbf((x1 - self.center) / self.ell, (x2 - self.center) / self.ell)  # (q1, q2)
        return kappa[:, :, None, None] * self.Bbar - torch.einsum("pjk,qlk->pqjl", V1, V2)

    def jet(self, x: Tensor) -> Jet:
        """Posterior moments and their derivatives at x (b, n), DESIGN §2.3, vectorised over the batch.

        With s = κ(x, x_1..k)∘w, w = ŪB̄e0, D_d = ∂(C(x)e0)/∂x_d = −s∘(x_d − X_d)/ℓ_d² and L the Cholesky
        factor of K, the rows of V = [L⁻¹C(x), L⁻¹D] (c + n, k) give every term through their Gram matrix:
        B = B̄ − (L⁻¹C)ᵀ(L⁻¹C), G = −(L⁻¹D)ᵀ(L⁻¹C), g = Ge0, beta12 = B̄₀₀Λ⁻¹ − (L⁻¹D)ᵀ(L⁻¹D), and
        J = ∂(M0 e0)/∂x + YᵀK⁻¹D. V is built in column blocks (L⁻ᵀ is triangular) and its Gram accumulated.
        """
        n, c = self.n, self.c
        prior_beta12 = torch.diag(self.Bbar[0, 0] / self.ell.square())
        parts: list[list[Tensor]] = [[] for _ in Jet._fields]
        for xb in torch.split(x, self._chunk(c + n)):
            xs = (xb - self.center) / self.ell.square()  # (b, n) centred: fewer digits lost in x_d − X_d
            kx = self._kx(xb)  # (b, k)
            gram = xb.new_zeros(len(xb), c + n, c + n)
            for V in self._column_blocks(kx, c + n):  # rows: L⁻¹C(x)e_j, then L⁻¹(s∘X_d)/ℓ_d²
                V[:, c:].addcmul_(xs[:, :, None], V[:, :1], value=-1.0)  # rows c.. become L⁻¹D_d
                gram.baddbmm_(V, V.mT)  # (b, c+n, c+n)
            G = -gram[:, c:, :c]  # (b, n, c)
            rest = kx @ self.P  # (b, n·c + n + n²)
            sa = rest[:, n * c : n * c + n]  # Σ_i s_i α_ia
            saX = rest[:, n * c + n :].reshape(len(xb), n, n)  # Σ_i s_i α_ia X_id / ℓ_d²
            chunk = Jet(
                M=prior_mean_at(self.prior_mean, xb, n, c) + rest[:, : n * c].reshape(len(xb), n, c),
                B=_symmetric(self.Bbar - gram[:, :c, :c]),
                A=self.A,
                J=self._prior_jacobian(xb) + saX - sa[:, :, None] * xs[:, None, :],
                g=G[:, :, 0],
                beta12=_symmetric(prior_beta12 - gram[:, c:, c:]),
                G=G,
            )
            for store, value in zip(parts, chunk, strict=True):
                store.append(value)
        return Jet(
            *(
                torch.cat(p) if name != "A" else self.A.clone()
                for name, p in zip(Jet._fields, parts, strict=True)
            )
        )

    def _column_blocks(self, kx: Tensor, cols: int) -> Iterator[Tensor]:
        """The column blocks (b, cols, ·) of V = (L⁻¹ diag(κ(x, X)) scales[:, :cols])ᵀ: GEMMs with the cached H
        (cols = c: H_post), or for at most _SMALL states one triangular solve with L, which does not read H."""
        b, k = kx.shape
        if b > _SMALL:
            for e, H, H_post in self.blocks:
                yield (kx[:, :e] @ (H if cols > self.c else H_post)).view(b, cols, -1)
        elif k:
            R = (kx.T[:, :, None] * self.scales[:, None, :cols]).reshape(k, b * cols)  # (k, b·cols)
            yield torch.linalg.solve_triangular(self.L, R, upper=False).view(k, b, cols).permute(1, 2, 0)

    def _chunk(self, blocks: int) -> int:
        """States per chunk so that a (b, blocks, k) buffer holds about `chunk_elements` floats."""
        return max(1, self.chunk_elements // max(1, blocks * self.k))

    def _kx(self, x: Tensor) -> Tensor:
        """κ(x, X_train), (b, k)."""
        return rbf((x - self.center) / self.ell, self.Xs)

    def _prior_jacobian(self, x: Tensor) -> Tensor:
        """∂(M0(x)e0)/∂x, (b, n, n)."""
        if self.prior_mean is None or isinstance(self.prior_mean, Tensor):
            return x.new_zeros(x.shape[0], self.n, self.n)
        with torch.enable_grad():
            return drift_jacobian(lambda z: self.prior_mean(z)[:, :, 0], x).detach()
