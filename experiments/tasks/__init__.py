"""The experiment definitions: Experiment 1 (`exp1`), the Algorithm-3 loop Experiments 2 and 3 share (`safe_rl`,
with `exp2` and `exp3` naming their data source), the rollout task, and what they share: the `Context` they are
given, the checks of their keys against the built system, the tables over seeds and the figures.

They import the library, `experiments.errors` and each other, never the application or the report.
"""
