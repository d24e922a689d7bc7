# Matrix variate GP over F = [f g] (thesis 2.6), ARD squared-exponential kernel, exact Kronecker likelihood.
# A fixed Adam budget from a data-based start (warm_start: false) regularises the fit: with noise-free Euler
# targets the exact optimum is degenerate (noise at its floor, huge lengthscales, overconfident posterior).
_target_: experiments.factories.mvgp
_partial_: true
iterations: 200         # Adam steps per fit (Experiment 1 admits 96% of the oracle-safe pairs; 89% at 100)
optimizer: adam
lr: 0.1
max_points: 500         # condition on at most 500 transitions ...
selection: variance     # ... chosen greedily by posterior variance (keeps the seed data); newest = the last 500
warm_start: false
