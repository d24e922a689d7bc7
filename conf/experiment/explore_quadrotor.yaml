# @package _global_
# Beyond the thesis: the figure 4.6 protocol on the planar quadrotor, two inputs and three barriers (the floor, both
# tilt limits). Exploration (re)starts along the task's way and must keep the vehicle level by itself: a random
# differential thrust tilts it past 0.5 rad within a few steps, so every explorer's proposals are verified (or, by
# the CBF-QP filter, repaired: one second-order cone per barrier in u in R^2) against all three.
# python run.py -m +experiment=explore_quadrotor
defaults:
  - override /env: quadrotor2d
  - override /model: mvgp
  - override /task: exp1_episodic

p: 0.95
zeta: 0.1
episodes: 4
horizon: 100

task:
  n_init: 100                   # seed data, safe transitions only (boxes: conf/env/quadrotor2d.yaml)

hydra:
  sweeper:
    params:
      explorer: random,ucb,qp_filter
      seed: 0,1,2,3,4             # every table is over five seeds (pair sets, seed data, exploration draws)

tracking:
  experiment: explore_quadrotor   # its own MLflow experiment (task exp1_episodic is shared with other experiment files)
