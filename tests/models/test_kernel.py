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
