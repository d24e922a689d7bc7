"""The LQR of a linearised model: the equilibrium input and the Riccati solution, shared by the affine policy's
initialisation (`safelearn.agents.affine`) and the backup controllers (`safelearn.backup`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg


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
