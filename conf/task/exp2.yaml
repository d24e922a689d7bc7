# Experiment 2 (thesis 4.6): model-free safety-constrained policy optimisation on the true system; the GP (refit
# after each episode on safely explored data) gives the chance constraint c of (3.7) only.
# Typed by experiments.tasks.safe_rl.SafeRLTask (registered as task_schema/exp2).
name: exp2
_target_: experiments.tasks.safe_rl.train
_partial_: true
assemble: experiments.tasks.exp2.assemble
check: experiments.tasks.exp2.check_params
objective: summary/eval_return
source: true_system             # the policy's experience: true_system (Experiment 2) | model (Experiment 3)
n_init: ${env.geometry.seed_data.size}   # seed data (safe transitions only) the GP starts from
init_low: ${env.geometry.seed_data.low}
init_high: ${env.geometry.seed_data.high}
segment: ${env.geometry.pairs.segment}
hold: ${env.geometry.pairs.hold}
explore_low: ${env.geometry.explore.low}      # safe exploration (Algorithm 3, lines 6-15) (re)starts here
explore_high: ${env.geometry.explore.high}
explore_horizon: ${env.geometry.explore.horizon}   # proposals per exploration phase
refit_every: 1                  # retrain the GP hyperparameters every k episodes (condition only in between)
patience: 10                    # restart exploration after this many consecutive rejections (null: never)
on_infeasible: skip             # QP explorer without an admissible action: skip (fail safe) | apply
start_check: refuse             # exploration box outside the ECBF invariant set: refuse | warn
eval_grid: ${env.geometry.evaluation.grid}    # the mean action is evaluated from this even grid of starts
eval_centre: ${oc.select:env.geometry.evaluation.centre,false}   # and from the start box's centre besides it
shield: none                    # none (thesis) | qp_filter: the policy's own actions pass the CBF-QP filter
shield_k_alpha: null            # the filter's ECBF gains; null: the system's (conf/env k_alpha)
trajectory_index: ${env.geometry.trajectory.index}
success_return: ${env.geometry.evaluation.success_return}   # null: the goal from every start; else every return >= it
success_hold: ${oc.select:env.geometry.evaluation.hold,null}   # a goal to keep: every start holds it over the last k steps
