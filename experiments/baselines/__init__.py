"""The baselines a user would pick instead (issue 16): stable-baselines3 SAC and PPO on the same gymnasium
environments, unconstrained and with the unsafe set as a reward penalty, judged like the project's own policies
(true-system steps to the first safe success, unsafe visits during training, the final evaluation from the
system's start grid). ``make baselines`` runs them (`experiments.baselines.train`), the REPORT section renders
``results/baselines.csv`` (`experiments.baselines.report`).
"""
