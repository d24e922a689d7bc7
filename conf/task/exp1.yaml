# Experiment 1 (thesis 4.5), Tables 4.3/4.4: one GP regression pass on the seed data, then verify the fixed set.
name: exp1
_target_: experiments.exp1.table_row
_partial_: true
assemble: experiments.exp1.assemble_table
objective: next/pct/admit_safe
n_pairs: 500                    # the fixed verification set
start_low: [-1.1, -0.03]        # segments start in this box, straddling the unsafe boundary x1 = -0.8
start_high: [-0.6, 0.0]
segment: 40                     # steps per randomized-policy segment
hold: 10                        # each random action is held this many steps
policy_low: [-1.0]              # left-biased randomized policy, so that the car crosses x1 = -0.8
policy_high: [0.0]
n_init: 100                     # seed data for the one regression pass (safe transitions only)
init_low: [-0.8, -0.01]
init_high: [-0.45, 0.01]
