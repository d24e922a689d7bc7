# The policy class the system's YAML chooses (conf/env/<name>.yaml, geometry.policy: a builder and its arguments):
# the thesis's RBF actor (safelearn.agents.policy.rbf_policy) on Mountain Car and the pendulum, an affine state
# feedback (safelearn.agents.affine.affine_policy) on the cart-pole and the quadrotor.
_target_: safelearn.agents.policy.system_policy
_partial_: true
build: ${env.geometry.policy}
