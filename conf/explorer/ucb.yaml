# Upper confidence bound (3.15)-(3.16): the most optimistic / informative candidate action, then verified.
_target_: experiments.app.factories.ucb
_partial_: true
beta: 2.0
n_candidates: 64
restrict_to_admitted: false   # thesis: select, then verify
