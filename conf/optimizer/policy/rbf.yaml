# The thesis's policy (4.3, Table 4.1): standard scaler + a union of RBF random features, fitted once on states
# drawn uniformly from the system's feature box (conf/env geometry.features), then frozen; a Gaussian actor on them.
_target_: safelearn.agents.policy.rbf_policy
_partial_: true
low: ${env.geometry.features.low}
high: ${env.geometry.features.high}
samples: 1000           # "1000 samples were randomly collected from the environment" (4.3)
n_features: 400
gammas: [5.0, 2.0, 1.0, 0.5]
min_std: 1.0e-5         # Table 4.1: softplus + 1e-5
