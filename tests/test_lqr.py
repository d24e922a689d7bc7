"""The shared LQR pieces against closed forms and autograd: the double integrator's Riccati solution, a
least-squares equilibrium clipped to the box, and the input term of the Jacobian."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from safelearn.envs.quadrotor2d import Quadrotor2DEnv
from safelearn.lqr import equilibrium_input, input_jacobian, riccati
from safelearn.models.oracle import OracleModel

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


@pytest.mark.parametrize("u_eq", [(0.3, -0.6), (0.0, 0.5)], ids=["both rotors", "one rotor"])
def test_the_input_term_of_the_jacobian_is_autograds_jacobian_of_the_input_columns_times_u_eq(u_eq):
    """∂(g(x)u_eq)/∂x of the quadrotor's true g at a tilted state, against torch.func's Jacobian (the oracle's
    mean is g itself); zero at u_eq = 0."""
    env = Quadrotor2DEnv()
    r = torch.tensor([0.3, 0.1, 0.8, -0.2, 0.4, 0.5], dtype=torch.float64)
    u_eq = np.array(u_eq)
    expected = torch.func.jacrev(lambda z: env.gain(z[None])[0] @ torch.as_tensor(u_eq))(r).numpy()
    assert np.abs(expected[[1, 3], 4]).min() > 0.15  # the tilt moves both accelerations
    np.testing.assert_allclose(input_jacobian(OracleModel(env), r, u_eq), expected, rtol=1e-7, atol=1e-8)
    assert not input_jacobian(OracleModel(env), r, np.zeros(2)).any()
