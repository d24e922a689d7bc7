# @package _global_
# Table 4.4: safety-constraint outcomes on 500 Mountain Car pairs for p in {0.99, 0.95, 0.80}, zeta = 0.1.
# python run.py -m +experiment=exp1_p
defaults:
  - override /env: mountain_car
  - override /model: mvgp
  - override /task: exp1

zeta: 0.1

tracking:
  experiment: exp1_p   # its own MLflow experiment (task exp1 is shared with other experiment files)

hydra:
  sweeper:
    params:
      p: 0.99,0.95,0.8
      seed: 0,1,2,3,4             # every table is over five seeds (pair sets, seed data, exploration draws)
