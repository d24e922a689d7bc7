# Experiment 1 (thesis 4.5), Tables 4.3/4.4: one GP regression pass on the seed data, then verify the fixed set.
# The boxes come from the system (conf/env/<name>.yaml, node `geometry`); counts and budgets are the task's.
# Typed by experiments.tasks.exp1.Exp1Task (registered as task_schema/exp1).
name: exp1
_target_: experiments.tasks.exp1.table_row
_partial_: true
assemble: experiments.tasks.exp1_tables.assemble_table
check: experiments.tasks.exp1.check_params
objective: next/pct/admit_safe
n_pairs: 500                    # the fixed verification set
start_low: ${env.geometry.pairs.start_low}
start_high: ${env.geometry.pairs.start_high}
policy_low: ${env.geometry.pairs.policy_low}
policy_high: ${env.geometry.pairs.policy_high}
segment: ${env.geometry.pairs.segment}
hold: ${env.geometry.pairs.hold}
safe_starts: ${env.geometry.pairs.safe_starts}
n_init: 100                     # seed data for the one regression pass (safe transitions only)
init_low: ${env.geometry.seed_data.low}
init_high: ${env.geometry.seed_data.high}
