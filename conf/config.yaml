# Primary config: run switches and the thesis knobs. Objects come from the groups below; an experiment file
# (conf/experiment/*.yaml) is added with `+experiment=NAME` and only changes what differs.
defaults:
  - safelearn_schema
  - env: mountain_car
  - model: mvgp
  - explorer: random
  - optimizer: none
  - task_schema@task: ${task}   # the chosen task's schema (experiments.app.schema), under its values
  - task: rollout
  - tracking: mlflow
  - paths: default
  - _self_

seed: 0            # one seed for everything: env resets, explorers, data sets, GP initialisation
p: 0.95            # probability threshold of the chance constraint (3.4), in (0, 1)
zeta: 0.1          # inter-triggering margin ζ of (3.4), >= 0
lam: 0.0           # Lagrange multiplier λ of the safety-constrained surrogate (3.11), >= 0
episodes: 2        # episodes of the task
horizon: null      # steps per episode; null = the environment's own limit (Mountain Car 999, pendulum 200)
bound: cantelli    # concentration bound of (3.6): cantelli (thesis) | gaussian (exact for relative degree 1)

hydra:
  job:
    chdir: false
  run:
    dir: ${paths.outputs}/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: ${paths.multirun}/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
