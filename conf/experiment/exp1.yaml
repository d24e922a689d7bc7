# @package _global_
# Table 4.3: safety-constraint outcomes on 500 Mountain Car pairs for zeta in {0.01, 0.1, 1, 10}, p = 0.95.
# One row: python run.py +experiment=exp1 zeta=0.1 ; the table: python run.py -m +experiment=exp1
defaults:
  - override /env: mountain_car
  - override /model: mvgp
  - override /task: exp1

p: 0.95
zeta: 0.1

hydra:
  sweeper:
    params:
      zeta: 0.01,0.1,1,10
      seed: 0,1,2,3,4             # every table is over five seeds (pair sets, seed data, exploration draws)
