"""Policies and beliefs with known outcomes, shared by the agents' tests."""

from __future__ import annotations

import math

import torch

from safelearn.models import OracleModel


def threshold(x: torch.Tensor) -> torch.Tensor:
    """Push with the velocity, but right whenever x1 < -0.65: reaches the goal without entering x1 < -0.8."""
    right = (x[:, 1:2] > 0) | (x[:, 0:1] < -0.65)
    return torch.where(right, 1.0, -1.0).to(torch.float64)


def pump(x: torch.Tensor) -> torch.Tensor:
    """The energy pump u = sign(v): reaches the goal through the unsafe set."""
    return torch.where(x[:, 1:2] >= 0, 1.0, -1.0).to(torch.float64)


# a cart-pole at rest on its right track end (h = 0 exactly) and 0.1 m past it
AT_THE_LIMIT = torch.tensor([[2.4, 0.0, 0.0, 0.0], [2.5, 0.0, 0.0, 0.0]], dtype=torch.float64)


class Blind(OracleModel):
    """A belief whose jet is not finite: every CBF-QP filter call fails (status "failed")."""

    def jet(self, x):
        jet = super().jet(x)
        return jet._replace(M=torch.full_like(jet.M, math.nan))
