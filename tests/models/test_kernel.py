"""The bounded-jitter Cholesky of the Gram matrix."""

import math

import pytest
import torch

from safelearn.models.kernel import cholesky

DT = torch.float64


def test_cholesky_jitter_then_error():
    singular = torch.ones(4, 4, dtype=DT)  # PSD, rank 1: needs jitter
    L = cholesky(singular, "K")
    torch.testing.assert_close(L @ L.T, singular, atol=1e-4, rtol=0)
    with pytest.raises(torch.linalg.LinAlgError, match="not positive definite"):
        cholesky(-torch.eye(3, dtype=DT), "K")
    with pytest.raises(torch.linalg.LinAlgError, match="non-finite"):
        cholesky(torch.full((2, 2), math.nan, dtype=DT), "K")


def test_the_first_jitter_is_1e_10_of_the_mean_diagonal():
    """K = vvᵀ, v = (1, 3), is singular; the first jitter, 1e-10 × mean diag K = 5e-10, already suffices."""
    v = torch.tensor([[1.0], [3.0]], dtype=DT)
    K = v @ v.T
    L = cholesky(K, "K")
    torch.testing.assert_close(L @ L.T - K, 5e-10 * torch.eye(2, dtype=DT), rtol=0, atol=1e-14)
