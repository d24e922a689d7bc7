# Matrix variate GP over F = [f g] (thesis 2.6), ARD squared-exponential kernel, exact Kronecker likelihood.
# Trained with the constructor defaults: the MAP hyperparameters (a floor on the noise-to-signal ratio, a broad
# lengthscale prior) by L-BFGS to convergence, each refit warm-started from the last (safelearn.models.training).
_target_: experiments.app.factories.mvgp
_partial_: true
max_points: 500         # condition on at most 500 transitions ...
selection: variance     # ... chosen greedily by posterior variance (keeps the seed data); newest = the last 500
incremental: true       # between refits, condition selects among the kept and the newly appended transitions only
