# No policy optimisation (Experiment 1 explores only). Experiments 2-3 add actor-critic optimizers here.
name: none
