# @package _global_
# Experiment 3 on the inverted pendulum (thesis 4.7, figures 4.15-4.16): model-based, p = 0.95, zeta = 0.1,
# lam = 0.1, 100 iterations, seeds 0-4. Start near upright (theta in pi +- 0.3), 200-step episodes, the episode
# ends outside the 135 deg cone or in the unsafe sector [22.5, 67.5] deg (conf/env/pendulum.yaml).
# python run.py +experiment=exp3_pendulum ; the protocol: python run.py -m +experiment=exp3_pendulum
defaults:
  - override /env: pendulum
  - override /model: mvgp
  - override /explorer: random
  - override /optimizer: actor_critic_tuned
  - override /task: exp3

p: 0.95
zeta: 0.1
lam: 0.1
episodes: 100                   # iterations of Algorithm 3

task:
  refit_every: 5                # retrain the GP hyperparameters every 5 iterations, condition in between
  shield: qp_filter             # beyond the thesis: the final policy is also evaluated behind the CBF-QP filter
  shield_k_alpha: [0.04, 0.4]   # its gains, poles at -0.2 1/s: the system's (4, 4) brake too late for |u| <= 7.5

tracking:
  experiment: exp3_pendulum   # its own MLflow experiment (task exp3 is shared with other experiment files)

hydra:
  sweeper:
    params:
      seed: 0,1,2,3,4
