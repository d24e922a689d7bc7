# @package _global_
# Beyond the thesis: the figure 4.6 protocol on the inverted pendulum, where the action has real authority over
# CBC^(2) (1/(m l^2) = 1 rad/s^2 per N m), so the CBF-QP filter (Algorithm 4) repairs actions instead of falling
# back. Exploration (re)starts near upright and would fall through the unsafe sector [22.5, 67.5] deg.
# python run.py -m +experiment=explore_pendulum
defaults:
  - override /env: pendulum
  - override /model: mvgp
  - override /task: exp1_episodic

p: 0.95
zeta: 0.1
episodes: 4
horizon: 100

task:
  n_init: 80                    # seed data, safe transitions only (boxes: conf/env/pendulum.yaml)

tracking:
  experiment: explore_pendulum   # its own MLflow experiment (task exp1_episodic is shared with other experiment files)

hydra:
  sweeper:
    params:
      explorer: random,ucb,qp_filter
      seed: 0,1,2,3,4             # every table is over five seeds (pair sets, seed data, exploration draws)

