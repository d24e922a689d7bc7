# @package _global_
# Beyond the thesis: Experiment 2 with the policy's own actions on the true system passed through the CBF-QP
# filter (3.17) of the current GP, and the final policy evaluated behind it as deployed; lam = 0 and 0.05, seeds
# 0-2 (a QP per step: make reproduce keeps 3 seeds here whatever SEEDS says).
# python run.py -m +experiment=exp2_shield
defaults:
  - exp2
  - _self_

task:
  shield: qp_filter

tracking:
  experiment: exp2_shield   # its own MLflow experiment (task exp2 is shared with other experiment files)

hydra:
  sweeper:
    params:
      seed: 0,1,2
