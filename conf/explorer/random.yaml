# Random selection (thesis 3.4.1): uniform actions in the box, verified before they touch the true system.
_target_: experiments.app.factories.random_explorer
_partial_: true
hold: 1                 # repeat each random action for this many steps
