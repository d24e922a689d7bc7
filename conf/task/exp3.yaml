# Experiment 3 (thesis 4.7): model-based safety-constrained actor-critic on GP rollouts (Algorithm 3 in full).
defaults:
  - exp2
  - _self_
name: exp3
_target_: experiments.exp3.train
assemble: experiments.exp3.assemble
check: experiments.exp3.check_params
rollouts: 32                    # model rollouts per iteration (batched)
model_horizon: null             # steps per model rollout; null = the episode horizon
rollout: mean                   # F from the posterior mean | sample: a matrix-normal draw per state and step
rollout_starts: initial         # initial: the initial-state distribution (thesis) | branch: visited true states
epochs: 1                       # passes of actor-critic updates over each iteration's model data
error_steps: 20                 # model/rollout_error: gap of model and true trajectories over this many steps
