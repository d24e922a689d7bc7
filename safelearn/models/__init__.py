"""Dynamics models: the matrix variate GP (thesis 2.6) and an oracle with the true dynamics."""

from safelearn.models.base import DynamicsModel, Jet, Posterior
from safelearn.models.mvgp import FitInfo, MatrixVariateGP
from safelearn.models.oracle import OracleModel

__all__ = ["DynamicsModel", "FitInfo", "Jet", "MatrixVariateGP", "OracleModel", "Posterior"]
