"""The moments of CBC⁽ʳ⁾ as a form in ū = [1; u]: c = E[w], Q = Cov(w) for relative degree 1 and 2, and the PSD
factor Q = LLᵀ (DESIGN §2.2-§2.3; `safelearn.safety.cbc_form` states the formulas and is the public entry).

Shapes: b states, n state and m action dimensions; c (b, 1+m), Q and L (b, 1+m, 1+m), ok (b,) bool.

The arithmetic runs in numpy on the model's tensors (views, no copies) and returns tensors: the operands are
2×2 and 3×3 blocks per state, where a numpy operation costs a fifth of a torch one (an exploration step builds
the form of one state; nothing differentiates through it).
"""

import numpy as np
import torch
from torch import Tensor

from safelearn.models.base import Jet, Posterior


def form_r1(post: Posterior | Jet, h: Tensor, a: Tensor, k_alpha: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """DESIGN §2.2 from the belief at the states (its M, B, A): c = Mᵀa + k1·h·e0, Q = (aᵀAa)·B; returns
    c (b, 1+m), Q (b, 1+m, 1+m), ok (b,)."""
    M, B, A = _np(post.M), _sym(_np(post.B)), _sym(_np(post.A))
    h, a = _np(h), _np(a)
    ok = _finite_rows(h, a, M, B) & bool(np.isfinite(A).all())
    c = _vm(a, M)  # (b, 1+m)
    c[:, 0] += float(k_alpha[0]) * h
    aAa = ((a @ A) * a).sum(-1)
    Q = aAa[:, None, None] * B
    return _tensors(c, Q, ok)


def form_r2(jet: Jet, h: Tensor, a: Tensor, H: Tensor, k_alpha: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """DESIGN §2.3 from the model's jet at the states: c = E[w], Q = Cov(w) (see
    :func:`safelearn.safety.cbc_form`); shapes as in form_r1."""
    M, J, g, G = (_np(t) for t in (jet.M, jet.J, jet.g, jet.G))
    B, A, beta12 = (_sym(_np(t)) for t in (jet.B, jet.A, jet.beta12))
    h, a, H = _np(h), _np(a), _sym(_np(H))
    ok = _finite_rows(h, a, H, M, B, J, g, beta12, G) & bool(np.isfinite(A).all())
    k1, k2 = float(k_alpha[0]), float(k_alpha[1])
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
    trHA = np.trace(HA, axis1=-2, axis2=-1)  # (b,)

    # Mean: E[pᵀq_j] = μ_pᵀμ_j + tr P_j,  tr P_j = B_0j tr(HA) + (Aa)ᵀG_j.
    c = _vm(mu_p, M) + b0 * trHA[:, None] + z  # (b, 1+m)
    c[:, 0] += k1 * h + k2 * (a * f).sum(-1)

    # Covariance of the products pᵀq_j (Isserlis).
    pAp = ((mu_p @ A) * mu_p).sum(-1)  # μ_pᵀAμ_p
    trSA = (Sigma_p * A.T).sum((-2, -1))  # tr(Σ_p A)
    Q = (pAp + trSA)[:, None, None] * B
    # μ_pᵀP_jᵀμ_k with P_jμ_p = B_0j·HAμ_p + G_j·(aᵀAμ_p): V[:, j] = P_jμ_p, term VᵀM plus its transpose.
    V = _mv(HA, mu_p)[:, :, None] * b0[:, None, :] + G * (Aa * mu_p).sum(-1)[:, None, None]
    VtM = _T(V) @ M  # (b, 1+m, 1+m)
    Q = Q + VtM + _T(VtM) + _T(M) @ Sigma_p @ M
    # tr(P_kP_j) = B_0jB_0k tr(HAHA) + B_0k rⱼ + B_0j r_k + z_j z_k,  r = Gᵀ(HA)ᵀAa.
    trHAHA = (HA * _T(HA)).sum((-2, -1))  # (b,)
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
    Q[:, :, 0] += k2 * y
    Q[:, 0, :] += k2 * y
    Q[:, 0, 0] += k2**2 * aAa * beta
    return _tensors(c, Q, ok)


def project_psd(c: Tensor, Q: Tensor, ok: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Symmetrise Q, project onto the PSD cone (eigh, clamp λ >= 0) and factor Q = LLᵀ, L = V diag(√λ): returns
    (c, L, ok), Q being L Lᵀ.

    Rows that are not ok, non-finite, or whose eigendecomposition fails come back with ok False and NaN in
    c, Q and L.
    """
    c, Q, ok = _np(c), _np(Q), _np(ok)
    ok = ok & np.isfinite(c).all(-1) & np.isfinite(Q).reshape(len(Q), -1).all(-1)
    Qs = np.where(ok[:, None, None], _sym(Q), 0.0)  # keep NaN away from LAPACK
    try:
        lam, vec = np.linalg.eigh(Qs)
    except np.linalg.LinAlgError:  # find the failing rows
        lam, vec, row_ok = _eigh_rowwise(Qs)
        ok = ok & row_ok
    ok = ok & np.isfinite(lam).all(-1) & np.isfinite(vec).reshape(len(vec), -1).all(-1)
    lam = np.where(ok[:, None], np.maximum(lam, 0.0), 0.0)
    L = vec * np.sqrt(lam)[:, None, :]
    # rows that are not ok carry NaN, so that a caller who ignores `ok` still fails safe
    return _tensors(np.where(ok[:, None], c, np.nan), np.where(ok[:, None, None], L, np.nan), ok)


def _eigh_rowwise(Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fallback after a failed batched eigh: decompose row by row, marking the rows that fail."""
    b, d = Q.shape[0], Q.shape[-1]
    lam, vec, row_ok = np.zeros((b, d)), np.zeros((b, d, d)), np.zeros(b, dtype=bool)
    for i in range(b):
        try:
            lam[i], vec[i] = np.linalg.eigh(Q[i])
            row_ok[i] = True
        except np.linalg.LinAlgError:
            pass
    return lam, vec, row_ok


def _np(t: Tensor) -> np.ndarray:
    """The float64 (or bool) array of a CPU tensor, shared, not copied."""
    return t.detach().numpy()


def _tensors(*arrays: np.ndarray) -> tuple[Tensor, ...]:
    return tuple(torch.from_numpy(np.ascontiguousarray(x)) for x in arrays)


def _T(S: np.ndarray) -> np.ndarray:
    """Transpose of the last two dimensions."""
    return np.swapaxes(S, -1, -2)


def _sym(S: np.ndarray) -> np.ndarray:
    return 0.5 * (S + _T(S))


def _finite_rows(*arrays: np.ndarray) -> np.ndarray:
    """(b,) True where every batched array's row is finite."""
    b = arrays[0].shape[0]
    return np.isfinite(np.concatenate([x.reshape(b, -1) for x in arrays], 1)).all(-1)


def _mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M_b v_b: (b, i, j), (b, j) -> (b, i)."""
    return (M @ v[:, :, None])[:, :, 0]


def _vm(v: np.ndarray, M: np.ndarray) -> np.ndarray:
    """v_bᵀ M_b: (b, i), (b, i, j) -> (b, j)."""
    return (v[:, None, :] @ M)[:, 0, :]
