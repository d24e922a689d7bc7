# Beyond the thesis: CMA-ES (pycma) over the mean weights of the thesis's actor on batched rollouts of the data
# source (the GP posterior mean in Experiment 3), candidates ranked feasible first (by return + progress shaping),
# infeasible ones by their total violation: no multiplier to tune. The system's YAML (geometry.policy_search)
# gives the training starts, the state margin and the progress shaping.
defaults:
  - policy: system
  - _self_
_target_: safelearn.agents.optimizers.cma.CMAPolicySearch
_partial_: true
constraint: chance      # chance: c < 0 (3.7) at every model step | state: h >= margin at every model step
popsize: ${oc.select:env.geometry.policy_search.popsize,21}   # a system may set its own (a small affine policy needs fewer)
sigma0: ${oc.select:env.geometry.policy_search.sigma0,1.0}   # 0.5 in the outside study; 1.0 found the first safe goal-reaching candidate in 7-13 instead of 12-28 generations (oracle, 3 seeds); a system may set its own (the scale of its weights)
generations: ${oc.select:env.geometry.policy_search.generations,40}   # generations of the first iteration ...
warm_generations: 5     # ... and of a later search, warm-started from the previous one ...
warm_every: ${env.geometry.policy_search.warm_every}   # ... on iterations 1 + k * warm_every
starts: ${env.geometry.policy_search.starts}
corners: ${oc.select:env.geometry.policy_search.corners,false}   # also train from the start box's corners
horizon: ${env.geometry.policy_search.horizon}
margin: ${env.geometry.policy_search.margin}
progress_index: ${env.geometry.policy_search.progress.index}
progress_weight: ${env.geometry.policy_search.progress.weight}
failed_c: 100.0         # c of a pair whose verification failed (a violation, fail safe)
patience: ${env.geometry.policy_search.patience}     # restart after this many generations without a better candidate (null: never)
trust: ${oc.select:env.geometry.policy_search.trust,null}   # null: off | in (0, 1]: a model step where the GP keeps more than this share of its prior variance breaks the constraint
