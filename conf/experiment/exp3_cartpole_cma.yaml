# @package _global_
# Beyond the thesis: Experiment 3 with CMA-ES policy search on the cart-pole (gymnasium's CartPole-v1 physics,
# four barriers): the affine state feedback LQR-initialised from the GP's mean, searched on GP-mean rollouts from
# the start box's corners and random draws under the joint chance constraint (3.7) of all four barriers, seeds 0-4.
# One run: python run.py +experiment=exp3_cma env=cartpole ; the protocol: python run.py -m +experiment=exp3_cartpole_cma
defaults:
  - override /env: cartpole
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: cma
  - override /task: exp3

p: 0.95
zeta: 0.1
lam: 0.0                        # CMA-ES has no multiplier (unused)
episodes: 8                     # iterations of Algorithm 3

tracking:
  experiment: exp3_cartpole_cma   # its own MLflow experiment (task exp3 is shared with other experiment files)

hydra:
  sweeper:
    params:
      optimizer.constraint: chance
      seed: 0,1,2,3,4
