# Experiment 2 (thesis 4.6): model-free safety-constrained actor-critic on the true system; the GP (refit after
# each episode on safely explored data) gives the chance constraint c of (3.7) only.
name: exp2
_target_: experiments.exp2.train
_partial_: true
assemble: experiments.exp2.assemble
check: experiments.exp2.check_params
objective: summary/eval_return
n_init: 100                     # seed data (safe transitions only) the GP starts from
init_low: ${env.geometry.seed_data.low}
init_high: ${env.geometry.seed_data.high}
segment: ${env.geometry.pairs.segment}
hold: ${env.geometry.pairs.hold}
explore_low: ${env.geometry.explore.low}      # safe exploration (Algorithm 3, lines 6-15) (re)starts here
explore_high: ${env.geometry.explore.high}
explore_horizon: 150            # proposals per exploration phase
refit_every: 1                  # retrain the GP hyperparameters every k episodes (condition only in between)
patience: 10                    # restart exploration after this many consecutive rejections (null: never)
on_infeasible: skip             # QP explorer without an admissible action: skip (fail safe) | apply
start_check: refuse             # exploration box outside the ECBF invariant set: refuse | warn
eval_starts: 5                  # the policy's mean action is evaluated from this many fixed start states
shield: none                    # none (thesis) | qp_filter: the policy's own actions pass the CBF-QP filter
shield_k_alpha: null            # the filter's ECBF gains; null: the system's (conf/env k_alpha)
multiplier: fixed               # fixed: lam as given | auto: dual ascent on the violation rate
multiplier_lr: 1.0              # auto: lam += lr * (violation rate - budget) after each episode
violation_budget: 0.0           # auto: allowed share of policy steps with c >= 0
trajectory_index: ${env.geometry.trajectory.index}
success_return: null            # success = the evaluation reaches the goal; or: eval return >= this value
