"""The moments of CBC⁽ʳ⁾ as a form in ū = [1; u]: c = E[w], Q = Cov(w) for relative degree 1 and 2, and the PSD
factor Q = LLᵀ (DESIGN §2.2-§2.3; `safelearn.safety.cbc_form` states the formulas and is the public entry).

Shapes: b states, n state and m action dimensions; c (b, 1+m), Q and L (b, 1+m, 1+m), ok (b,) bool.
"""

import torch
from torch import Tensor

from safelearn.models.base import DynamicsModel


def form_r1(
    model: DynamicsModel, x: Tensor, h: Tensor, a: Tensor, k_alpha: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """DESIGN §2.2: c = Mᵀa + k1·h·e0, Q = (aᵀAa)·B; returns c (b, 1+m), Q (b, 1+m, 1+m), ok (b,)."""
    post = model.posterior(x)
    M, B, A = post.M, _sym(post.B), _sym(post.A)
    ok = _finite_rows(h, a, M, B) & bool(torch.isfinite(A).all())
    c = _vm(a, M)  # (b, 1+m)
    c[:, 0] += k_alpha[0] * h
    aAa = ((a @ A) * a).sum(-1)
    Q = aAa[:, None, None] * B
    return c, Q, ok


def form_r2(
    model: DynamicsModel, x: Tensor, h: Tensor, a: Tensor, H: Tensor, k_alpha: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """DESIGN §2.3 as a form: c = E[w], Q = Cov(w) (see :func:`safelearn.safety.cbc_form`); shapes as in form_r1."""
    jet = model.jet(x)
    M, B, A, J, g, beta12, G = jet.M, _sym(jet.B), _sym(jet.A), jet.J, jet.g, _sym(jet.beta12), jet.G
    ok = _finite_rows(h, a, H, M, B, J, g, beta12, G) & bool(torch.isfinite(A).all())
    k1, k2 = k_alpha[0], k_alpha[1]
    H = _sym(H)
    beta = B[:, 0, 0]  # (b,)
    b0 = B[:, 0, :]  # (b, 1+m)  B_0j
    f = M[:, :, 0]  # (b, n)    posterior drift mean
    Aa = a @ A  # (b, n)
    aAa = (a * Aa).sum(-1)  # (b,)
    HA = H @ A  # (b, n, n)
    HAa = _mv(H, Aa)  # (b, n)
    mu_p = _mv(H, f) + _vm(a, J)  # (b, n)  H M e0 + Jᵀa
    Sigma_p = (
        beta[:, None, None] * (HA @ H)
        + HAa[:, :, None] * g[:, None, :]
        + g[:, :, None] * HAa[:, None, :]
        + aAa[:, None, None] * beta12
    )  # (b, n, n)
    Cpl = beta[:, None] * HAa + aAa[:, None] * g  # (b, n)  Cov(p, L_f h)
    z = _vm(Aa, G)  # (b, 1+m)  (Aa)ᵀG_j
    trHA = torch.diagonal(HA, dim1=-2, dim2=-1).sum(-1)  # (b,)

    # Mean: E[pᵀq_j] = μ_pᵀμ_j + tr P_j,  tr P_j = B_0j tr(HA) + (Aa)ᵀG_j.
    c = _vm(mu_p, M) + b0 * trHA[:, None] + z  # (b, 1+m)
    c[:, 0] += k1 * h + k2 * (a * f).sum(-1)

    # Covariance of the products pᵀq_j (Isserlis).
    pAp = ((mu_p @ A) * mu_p).sum(-1)  # μ_pᵀAμ_p
    trSA = (Sigma_p * A.T).sum((-2, -1))  # tr(Σ_p A)
    Q = (pAp + trSA)[:, None, None] * B
    # μ_pᵀP_jᵀμ_k with P_jμ_p = B_0j·HAμ_p + G_j·(aᵀAμ_p): V[:, j] = P_jμ_p, term VᵀM plus its transpose.
    V = _mv(HA, mu_p)[:, :, None] * b0[:, None, :] + G * (Aa * mu_p).sum(-1)[:, None, None]
    VtM = V.mT @ M  # (b, 1+m, 1+m)
    Q = Q + VtM + VtM.mT + M.mT @ Sigma_p @ M
    # tr(P_kP_j) = B_0jB_0k tr(HAHA) + B_0k rⱼ + B_0j r_k + z_j z_k,  r = Gᵀ(HA)ᵀAa.
    trHAHA = (HA * HA.mT).sum((-2, -1))  # (b,)
    rvec = _vm(_vm(Aa, HA), G)  # (b, 1+m)
    Q = Q + trHAHA[:, None, None] * (b0[:, :, None] * b0[:, None, :])
    Q = (
        Q
        + rvec[:, :, None] * b0[:, None, :]
        + b0[:, :, None] * rvec[:, None, :]
        + z[:, :, None] * z[:, None, :]
    )
    # The k2·L_f h term enters w_0 only: Cov(pᵀq_j, L_f h) = B_j0·μ_pᵀAa + μ_jᵀCov(p, L_f h).
    y = b0 * (mu_p * Aa).sum(-1)[:, None] + _vm(Cpl, M)  # (b, 1+m)
    Q = Q.clone()
    Q[:, :, 0] += k2 * y
    Q[:, 0, :] += k2 * y
    Q[:, 0, 0] += k2**2 * aAa * beta
    return c, Q, ok


def project_psd(c: Tensor, Q: Tensor, ok: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Symmetrise Q, project onto the PSD cone (eigh, clamp λ >= 0) and factor Q = LLᵀ, L = V diag(√λ): returns
    (c, L, ok), Q being L Lᵀ.

    Rows that are not ok, non-finite, or whose eigendecomposition fails come back with ok False and NaN in
    c, Q and L.
    """
    ok = ok & torch.isfinite(c).all(-1) & torch.isfinite(Q).flatten(1).all(-1)
    Qs = torch.where(ok[:, None, None], _sym(Q), torch.zeros_like(Q))  # keep NaN away from LAPACK
    try:
        lam, vec = torch.linalg.eigh(Qs)
    except (RuntimeError, ValueError):  # torch.linalg.LinAlgError is a RuntimeError; find the failing rows
        lam, vec, row_ok = _eigh_rowwise(Qs)
        ok = ok & row_ok
    ok = ok & torch.isfinite(lam).all(-1) & torch.isfinite(vec).flatten(1).all(-1)
    lam = torch.where(ok[:, None], lam.clamp(min=0.0), torch.zeros_like(lam))
    L = vec * lam.sqrt()[:, None, :]
    nan = float("nan")  # rows that are not ok carry NaN, so that a caller who ignores `ok` still fails safe
    L = torch.where(ok[:, None, None], L, torch.full_like(L, nan))
    c = torch.where(ok[:, None], c, torch.full_like(c, nan))
    return c, L, ok


def _eigh_rowwise(Q: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Fallback after a failed batched eigh: decompose row by row, marking the rows that fail."""
    b, d = Q.shape[0], Q.shape[-1]
    lam = torch.zeros(b, d, dtype=Q.dtype)
    vec = torch.zeros(b, d, d, dtype=Q.dtype)
    row_ok = torch.zeros(b, dtype=torch.bool)
    for i in range(b):
        try:
            lam[i], vec[i] = torch.linalg.eigh(Q[i])
            row_ok[i] = True
        except (RuntimeError, ValueError):
            pass
    return lam, vec, row_ok


def _sym(S: Tensor) -> Tensor:
    return 0.5 * (S + S.mT)


def _finite_rows(*tensors: Tensor) -> Tensor:
    """(b,) True where every batched tensor's row is finite."""
    b = tensors[0].shape[0]
    return torch.isfinite(torch.cat([t.reshape(b, -1) for t in tensors], 1)).all(-1)


def _mv(M: Tensor, v: Tensor) -> Tensor:
    """M_b v_b: (b, i, j), (b, j) -> (b, i) (a batched product, cheaper than einsum for small b)."""
    return (M @ v[:, :, None]).squeeze(-1)


def _vm(v: Tensor, M: Tensor) -> Tensor:
    """v_bᵀ M_b: (b, i), (b, i, j) -> (b, j)."""
    return (v[:, None, :] @ M).squeeze(1)
