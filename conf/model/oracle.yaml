# The true F of the environment with zero covariance: the reference any experiment can be rerun against.
_target_: experiments.factories.oracle
_partial_: true
