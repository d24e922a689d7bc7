# CBF-QP safety filter (3.17) around a random base explorer (Algorithm 4): closed form for m = 1, a Clarabel SOCP else.
_target_: experiments.app.factories.qp_filter
_partial_: true
base:
  _target_: experiments.app.factories.random_explorer
  _partial_: true
  hold: 1
