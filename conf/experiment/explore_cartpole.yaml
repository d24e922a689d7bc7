# @package _global_
# Beyond the thesis: the figure 4.6 protocol on the cart-pole, four barriers at once (both track ends, both pole
# limits). Exploration (re)starts along the task's way and must keep the pole up by itself: random forces make
# it fall within a second, so every explorer's proposals are verified (or repaired) against all four.
# python run.py -m +experiment=explore_cartpole
defaults:
  - override /env: cartpole
  - override /model: mvgp
  - override /task: exp1_episodic

p: 0.95
zeta: 0.1
episodes: 4
horizon: 100

task:
  n_init: 100                   # seed data, safe transitions only (boxes: conf/env/cartpole.yaml)

hydra:
  sweeper:
    params:
      explorer: random,ucb,qp_filter
      seed: 0,1,2,3,4             # every table is over five seeds (pair sets, seed data, exploration draws)

tracking:
  experiment: explore_cartpole   # its own MLflow experiment (task exp1_episodic is shared with other experiment files)
