# Roll out the explorer on the true system (no verification): per-episode return, steps, goal, unsafe visits.
# Typed by experiments.tasks.rollout.RolloutTask (registered as task_schema/rollout).
name: rollout
_target_: experiments.tasks.rollout.run
_partial_: true
