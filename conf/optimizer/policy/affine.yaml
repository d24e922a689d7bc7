# An affine state feedback u = clip(b + K (x - x_ref)) (+ optional RBF terms), LQR-initialised from the GP's mean
# linearised at x_ref on the first policy search (safelearn.agents.affine). The reference comes from the system.
_target_: safelearn.agents.affine.affine_policy
_partial_: true
reference: ${env.geometry.policy.reference}
init: lqr
lqr_q: null             # state weights of the LQR start (null: ones)
lqr_r: 1.0
std: 0.3
rbf_features: 0         # RBF terms W phi(x) on the thesis's features (0: none)
