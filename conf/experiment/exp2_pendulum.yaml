# @package _global_
# Beyond the thesis: Experiment 2's model-free protocol on the inverted pendulum, the reference the model-based
# Experiment 3 on the pendulum is compared with (true-system steps to 80 % of the return ceiling).
# python run.py -m +experiment=exp2_pendulum
defaults:
  - override /env: pendulum
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: actor_critic
  - override /task: exp2

p: 0.95
zeta: 0.1
lam: 0.1
episodes: 100

task:
  n_init: 80
  explore_horizon: 100
  success_return: 800           # 80 % of the return ceiling eps1 * T = 5 * 200
  refit_every: 5

optimizer:                      # the thesis's 4e-5 / 1e-5 do not learn in 8 episodes (README): the rates that do
  actor_lr: 1.0e-3
  critic_lr: 1.0e-2

hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4
