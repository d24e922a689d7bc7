# Experiment 1, figure 4.6: safe exploration episodes, GP refit each episode, verification of the fixed set.
# Typed by experiments.tasks.exp1.EpisodicTask (registered as task_schema/exp1_episodic).
defaults:
  - exp1
  - _self_
name: exp1_episodic
_target_: experiments.tasks.exp1.episodic
assemble: experiments.tasks.exp1_tables.assemble_comparison
objective: summary/admit_safe
n_init: 30
explore_low: ${env.geometry.explore.low}      # exploration (re)starts uniformly in this safe box
explore_high: ${env.geometry.explore.high}
patience: 10                    # restart after this many consecutive rejected proposals (null: never)
on_infeasible: skip             # Algorithm 4 when the QP has no admissible action: skip (fail safe) | apply
start_check: refuse             # exploration box outside the ECBF invariant set: refuse | warn
