# @package _global_
# Experiment 2 (thesis 4.6, figures 4.7-4.10): model-free policy optimisation on Mountain Car, p = 0.95,
# zeta = 0.1, 8 episodes; lam = 0 (figures 4.7/4.8) and lam = 0.05 (figures 4.9/4.10), seeds 0-4.
# One run: python run.py +experiment=exp2 lam=0.05 ; the protocol: python run.py -m +experiment=exp2
defaults:
  - override /env: mountain_car
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: actor_critic
  - override /task: exp2

env:
  integrator: semi_implicit     # Gym's physics; explicit Euler injects energy (full throttle climbs the hill)
p: 0.95
zeta: 0.1
lam: 0.05
episodes: 8

optimizer:                      # the thesis's 4e-5 / 1e-5 do not learn in 8 episodes (README): the rates that do
  actor_lr: 1.0e-3
  critic_lr: 1.0e-2

hydra:
  sweeper:
    params:
      lam: 0,0.05
      seed: 0,1,2,3,4
