"""The shared LQR pieces against closed forms: the double integrator's Riccati solution and a least-squares
equilibrium clipped to the box."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safelearn.lqr import equilibrium_input, riccati

DOUBLE_INTEGRATOR = (np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]))


def test_the_double_integrators_riccati_solution_is_its_closed_form():
    """ẍ = u, Q = I, R = 1: P = [[√3, 1], [1, √3]], so K = −BᵀP = −(1, √3)."""
    A, B = DOUBLE_INTEGRATOR
    P = riccati(A, B, (1.0, 1.0), 1.0)
    np.testing.assert_allclose(P, [[math.sqrt(3), 1.0], [1.0, math.sqrt(3)]], rtol=1e-10)
    np.testing.assert_allclose(-(B.T @ P), [[-1.0, -math.sqrt(3)]], rtol=1e-10)


def test_the_double_integrators_riccati_solution_weighs_each_state_and_the_input_as_asked():
    """Q = diag(4, 1), R = 2: the Riccati equation's entries give p12 = √(q1 r) = 2√2, p22 = √(r (q2 + 2 p12)) and
    p11 = p12 p22 / r, so the gain −BᵀP/r = −(p12, p22)/2 (a state weight read as 1 or R taken as 1 or 1/r is
    another P)."""
    A, B = DOUBLE_INTEGRATOR
    p12 = math.sqrt(8.0)
    p22 = math.sqrt(2.0 * (1.0 + 2.0 * p12))
    P = riccati(A, B, (4.0, 1.0), 2.0)
    np.testing.assert_allclose(P, [[p12 * p22 / 2.0, p12], [p12, p22]], rtol=1e-10)
    np.testing.assert_allclose(-(B.T @ P) / 2.0, [[-p12 / 2.0, -p22 / 2.0]], rtol=1e-10)


@pytest.mark.parametrize(
    ("A", "B"),
    [
        (
            np.array([[1.0, 0.0], [0.0, 0.0]]),
            np.array([[0.0], [1.0]]),
        ),  # an unstable mode the input cannot reach
        (np.array([[0.0, 1.0], [math.nan, 0.0]]), np.array([[0.0], [1.0]])),  # a non-finite linearisation
    ],
    ids=["uncontrollable", "non-finite"],
)
def test_no_stabilising_solution_is_none(A, B):
    assert riccati(A, B, (1.0, 1.0), 1.0) is None


def test_the_equilibrium_input_is_least_squares_then_clipped():
    """f = (0, −2), B = (0, 1)ᵀ: b = 2 cancels the drift; in the box [−1, 1] it is 1."""
    M = np.array([[0.0, 0.0], [-2.0, 1.0]])
    np.testing.assert_allclose(equilibrium_input(M, np.array([-5.0]), np.array([5.0])), [2.0])
    np.testing.assert_allclose(equilibrium_input(M, np.array([-1.0]), np.array([1.0])), [1.0])
    with pytest.raises(np.linalg.LinAlgError):
        equilibrium_input(np.array([[0.0, math.nan], [-2.0, 1.0]]), np.array([-1.0]), np.array([1.0]))
