# @package _global_
# Figure 4.6 and the explorer comparison: episodic safe exploration on Mountain Car, p = 0.95, zeta = 0.1.
# One explorer: python run.py +experiment=exp1_episodic explorer=qp_filter
# All three:    python run.py -m +experiment=exp1_episodic
defaults:
  - override /env: mountain_car
  - override /model: mvgp
  - override /task: exp1_episodic

p: 0.95
zeta: 0.1
episodes: 8
horizon: 150

hydra:
  sweeper:
    params:
      explorer: random,ucb,qp_filter
      seed: 0,1,2,3,4             # every table is over five seeds (pair sets, seed data, exploration draws)
