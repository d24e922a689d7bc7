"""Dynamics models: the matrix variate GP (thesis 2.6), an oracle with the true dynamics, and rollouts."""

from safelearn.models.base import DynamicsModel, Jet, Posterior
from safelearn.models.mvgp import SELECTIONS, MatrixVariateGP
from safelearn.models.oracle import OracleModel
from safelearn.models.rollout import Rollout, model_rollout, rollout_error, sample_dynamics, true_rollout
from safelearn.models.training import FitInfo

__all__ = [
    "SELECTIONS",
    "DynamicsModel",
    "FitInfo",
    "Jet",
    "MatrixVariateGP",
    "OracleModel",
    "Posterior",
    "Rollout",
    "model_rollout",
    "rollout_error",
    "sample_dynamics",
    "true_rollout",
]
