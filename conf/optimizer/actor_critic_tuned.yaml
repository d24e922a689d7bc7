# The actor-critic as Experiments 2 and 3 run it: the thesis's 4e-5 / 1e-5 do not learn within the thesis's
# budgets (README), so these rates; three passes over each iteration's model data (Experiment 3).
defaults:
  - actor_critic
  - _self_
actor_lr: 1.0e-3
critic_lr: 1.0e-2
epochs: 3
