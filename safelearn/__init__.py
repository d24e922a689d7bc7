"""safelearn: safe model-based RL for control-affine systems with probabilistic CBFs on a matrix variate GP."""
