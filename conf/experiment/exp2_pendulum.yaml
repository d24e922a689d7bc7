# @package _global_
# Beyond the thesis: Experiment 2's model-free protocol on the inverted pendulum, the reference the model-based
# Experiment 3 on the pendulum is compared with (true-system steps to 80 % of the return ceiling).
# python run.py -m +experiment=exp2_pendulum
defaults:
  - override /env: pendulum
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: actor_critic_tuned
  - override /task: exp2

p: 0.95
zeta: 0.1
lam: 0.1
episodes: 100

task:
  refit_every: 5

tracking:
  experiment: exp2_pendulum   # its own MLflow experiment (task exp2 is shared with other experiment files)

hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4
