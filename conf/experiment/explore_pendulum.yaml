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
  start_low: [0.2, -1.5]        # pair set around and inside the unsafe sector
  start_high: [2.0, 1.5]
  policy_low: [-7.5]
  policy_high: [7.5]
  segment: 15
  hold: 3
  n_init: 80                    # seed data, safe transitions only
  init_low: [1.6, -0.5]
  init_high: [3.6, 0.5]
  explore_low: [2.6, -0.3]      # exploration (re)starts between 149 and 195 deg
  explore_high: [3.4, 0.3]

hydra:
  sweeper:
    params:
      explorer: random,ucb,qp_filter
