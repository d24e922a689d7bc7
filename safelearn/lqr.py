"""The LQR of a linearised model: the equilibrium input, the input term of the Jacobian and the Riccati solution,
shared by the affine policy's initialisation (`safelearn.agents.affine`) and the backup controllers
(`safelearn.backup`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg
import torch
from torch import Tensor

from safelearn.models.base import DynamicsModel


def equilibrium_input(M: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The input b with f + B b ≈ 0 in least squares, clipped to [low, high]: M = [f, B] (n, 1+m) -> (m,).

    Raises:
        numpy.linalg.LinAlgError: where B is not finite (the least-squares solve does not converge).
    """
    f, B = M[:, 0], M[:, 1:]
    return np.clip(np.linalg.lstsq(B, -f, rcond=None)[0], low, high)


def riccati(A: np.ndarray, B: np.ndarray, q: Sequence[float], r: float) -> np.ndarray | None:
    """P of the continuous algebraic Riccati equation AᵀP + PA − PB(rI)⁻¹BᵀP + diag(q) = 0, whose LQR gain is
    K = −BᵀP/r: (n, n), None where it has no finite stabilising solution (an uncontrollable or non-finite
    linearisation)."""
    try:
        P = scipy.linalg.solve_continuous_are(A, B, np.diag(q), r * np.eye(B.shape[1]))
    except (np.linalg.LinAlgError, ValueError):
        return None
    return P if np.isfinite(P).all() else None


def input_jacobian(model: DynamicsModel, reference: Tensor, u_eq: np.ndarray) -> np.ndarray:
    """∂(G(x)u_eq)/∂x at the reference r (n,), G the input columns of the model's posterior mean: (n, n). With the
    drift's Jacobian it is the Jacobian of ẋ at (r, u_eq), what the linearisation needs wherever u_eq ≠ 0 (the
    quadrotor's hover thrust tilts with it; zero for the cart-pole upright); by central differences of the mean
    (the oracle's mean carries no autograd graph)."""
    n = reference.numel()
    u = torch.as_tensor(u_eq, dtype=reference.dtype)
    if not bool(u.any()):
        return np.zeros((n, n))
    step = 1e-6 * torch.clamp(reference.abs(), min=1.0)  # (n,)
    probes = torch.cat([reference + torch.diag(step), reference - torch.diag(step)])  # (2n, n)
    with torch.no_grad():
        xdot = model.mean(probes)[:, :, 1:] @ u  # (2n, n)
    return ((xdot[:n] - xdot[n:]) / (2 * step[:, None])).T.numpy()
