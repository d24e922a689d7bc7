# @package _global_
# Table 4.3 with the true dynamics (the oracle model: true F, zero variance): the reference every GP row is
# read against. python run.py -m +experiment=exp1_oracle
defaults:
  - exp1
  - override /model: oracle
  - _self_

tracking:
  experiment: exp1_oracle   # its own MLflow experiment (task exp1 is shared with other experiment files)
