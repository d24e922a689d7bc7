"""safelearn: safe model-based RL for control-affine systems with probabilistic CBFs on a matrix variate GP."""

from safelearn import envs  # noqa: F401  (registers every system with gymnasium)
