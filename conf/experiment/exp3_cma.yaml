# @package _global_
# Beyond the thesis: Experiment 3's protocol on Mountain Car (the same GP, exploration and true-system data,
# 8 iterations) with CMA-ES policy search in place of the actor-critic, under the thesis's chance constraint
# (3.7) at every model step (constraint=chance) or the state margin h >= 0.05 (constraint=state), seeds 0-4.
# One run: python run.py +experiment=exp3 optimizer=cma ; the protocol: python run.py -m +experiment=exp3_cma
defaults:
  - override /env: mountain_car_gym
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: cma
  - override /task: exp3

p: 0.95
zeta: 0.1
lam: 0.0                        # CMA-ES has no multiplier (unused)
episodes: 8                     # iterations of Algorithm 3

tracking:
  experiment: exp3_cma   # its own MLflow experiment (task exp3 is shared with other experiment files)

hydra:
  sweeper:
    params:
      optimizer.constraint: chance,state
      seed: 0,1,2,3,4
