# No policy optimisation (Experiment 1 explores only); optimizer=actor_critic for Experiments 2-3.
name: none
