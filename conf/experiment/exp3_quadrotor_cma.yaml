# @package _global_
# Beyond the thesis: Experiment 3 with CMA-ES policy search on the planar quadrotor (two inputs, three barriers):
# the affine state feedback u = clip(b + K(x - x_ref)) about hover at the target, LQR-initialised from the GP's
# mean, searched on GP-mean rollouts from the hover box's 64 corners and random draws under the joint chance
# constraint (3.7) of the floor and both tilt limits, seeds 0-4; judged from the 64 corners and the centre.
# One run: python run.py +experiment=exp3_cma env=quadrotor2d ; the protocol: python run.py -m +experiment=exp3_quadrotor_cma
defaults:
  - override /env: quadrotor2d
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: cma
  - override /task: exp3

p: 0.95
zeta: 0.1
lam: 0.0                        # CMA-ES has no multiplier (unused)
episodes: 8                     # iterations of Algorithm 3

tracking:
  experiment: exp3_quadrotor_cma   # its own MLflow experiment (task exp3 is shared with other experiment files)

hydra:
  sweeper:
    params:
      optimizer.constraint: chance
      seed: 0,1,2,3,4
