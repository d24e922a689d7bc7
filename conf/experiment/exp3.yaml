# @package _global_
# Experiment 3 (thesis 4.7, figures 4.11-4.14): model-based policy optimisation on the GP, Mountain Car,
# p = 0.95, zeta = 0.1, 8 iterations; lam = 0 (figures 4.11/4.12) and lam = 0.05 (figures 4.13/4.14), seeds 0-4.
# One run: python run.py +experiment=exp3 ; the protocol: python run.py -m +experiment=exp3
defaults:
  - override /env: mountain_car_gym
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: actor_critic_tuned
  - override /task: exp3

p: 0.95
zeta: 0.1
lam: 0.05
episodes: 8                     # iterations of Algorithm 3

hydra:
  sweeper:
    params:
      lam: 0,0.05
      seed: 0,1,2,3,4
