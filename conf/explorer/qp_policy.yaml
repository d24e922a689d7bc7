# Algorithm 4 with the current policy as pi_exp: the CBF-QP filter (3.17) repairs the policy's samples.
_target_: experiments.app.factories.qp_filter
_partial_: true
base:
  _target_: experiments.app.factories.policy_explorer
  _partial_: true
