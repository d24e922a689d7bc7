# @package _global_
# Experiment 2 (thesis 4.6, figures 4.7-4.10): model-free policy optimisation on Mountain Car, p = 0.95,
# zeta = 0.1, 8 episodes; lam = 0 (figures 4.7/4.8) and lam = 0.05 (figures 4.9/4.10), seeds 0-4.
# One run: python run.py +experiment=exp2 lam=0.05 ; the protocol: python run.py -m +experiment=exp2
defaults:
  - override /env: mountain_car_gym
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: actor_critic_tuned
  - override /task: exp2

p: 0.95
zeta: 0.1
lam: 0.05
episodes: 8

hydra:
  sweeper:
    params:
      lam: 0,0.05
      seed: 0,1,2,3,4
