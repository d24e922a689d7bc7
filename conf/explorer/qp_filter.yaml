# CBF-QP safety filter (3.17) around a random base explorer (Algorithm 4), solved with osqp / closed form.
_target_: experiments.app.factories.qp_filter
_partial_: true
base:
  _target_: experiments.app.factories.random_explorer
  _partial_: true
  hold: 1
