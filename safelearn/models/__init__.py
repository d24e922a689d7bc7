"""Dynamics models: the matrix variate GP (thesis 2.6) and an oracle with the true dynamics."""

from safelearn.models.base import DynamicsModel, Jet, Posterior

__all__ = ["DynamicsModel", "Jet", "Posterior"]
