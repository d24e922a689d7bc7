# @package _global_
# Beyond the thesis: Table 4.3's protocol on the planar quadrotor, two inputs and three barriers at once (the
# floor and both tilt limits; a pair is unsafe if any barrier is), zeta in {0.01, 0.1, 1, 10} at p = 0.95, one GP
# regression pass on 200 safe transitions (F is 6 x 3).
# One row: python run.py +experiment=exp1 env=quadrotor2d zeta=0.1 ; the table: python run.py -m +experiment=exp1_quadrotor
defaults:
  - override /env: quadrotor2d
  - override /model: mvgp
  - override /task: exp1

p: 0.95
zeta: 0.1

task:
  n_init: 200                   # a 6-state, 2-input system: twice the thesis systems' seed data

tracking:
  experiment: exp1_quadrotor    # its own MLflow experiment (task exp1 is shared with other experiment files)

hydra:
  sweeper:
    params:
      zeta: 0.01,0.1,1,10
      seed: 0,1,2,3,4             # every table is over five seeds (pair sets, seed data, exploration draws)
