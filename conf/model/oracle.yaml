# The true F of the environment with zero covariance: the reference any experiment can be rerun against.
_target_: experiments.app.factories.oracle
_partial_: true
