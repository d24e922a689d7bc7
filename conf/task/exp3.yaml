# Experiment 3 (thesis 4.7): model-based safety-constrained policy optimisation on GP rollouts (Algorithm 3 in
# full): the same outer loop as Experiment 2, with the learned model as the policy's data source.
# Typed by experiments.tasks.safe_rl.ModelBasedTask (registered as task_schema/exp3).
defaults:
  - exp2
  - _self_
name: exp3
assemble: experiments.tasks.exp3.assemble
check: experiments.tasks.exp3.check_params
source: model
model_horizon: ${oc.select:env.geometry.policy_search.model_horizon,null}   # steps per model rollout; null = the episode horizon (a system may run them longer)
rollout: mean                   # F from the posterior mean | sample: a matrix-normal draw per state and step
rollout_starts: initial         # initial: the initial-state distribution (thesis) | branch: visited true states
error_steps: 20                 # model/rollout_error: gap of model and true trajectories over this many steps
