# Matrix variate GP over F = [f g] (thesis 2.6), ARD squared-exponential kernel, exact Kronecker likelihood.
_target_: experiments.factories.mvgp
_partial_: true
iterations: 100
optimizer: adam
lr: 0.05
max_points: 500         # keep the newest 500 transitions
warm_start: true
