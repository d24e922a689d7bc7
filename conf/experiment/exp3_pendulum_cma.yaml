# @package _global_
# Beyond the thesis: Experiment 3 on the inverted pendulum (100 iterations, the same GP, exploration and
# true-system data) with CMA-ES policy search in place of the actor-critic, under the chance constraint (3.7)
# or the state margin h >= 0.2 at every model step, seeds 0-4; evaluated without the shield.
# One run: python run.py +experiment=exp3_pendulum optimizer=cma ; the protocol: python run.py -m +experiment=exp3_pendulum_cma
defaults:
  - override /env: pendulum
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: cma
  - override /task: exp3

p: 0.95
zeta: 0.1
lam: 0.0                        # CMA-ES has no multiplier (unused)
episodes: 100                   # iterations of Algorithm 3

task:
  refit_every: 5                # as exp3_pendulum: retrain the GP hyperparameters every 5 iterations

tracking:
  experiment: exp3_pendulum_cma   # its own MLflow experiment (task exp3 is shared with other experiment files)

hydra:
  sweeper:
    params:
      optimizer.constraint: chance,state
      seed: 0,1,2,3,4
