"""The experiments of the thesis on the safelearn library, in three layers that import only downwards:

- `experiments.tasks`: the experiment definitions (Experiment 1, the Algorithm-3 loop of Experiments 2-3, the
  rollout task), their parameters, checks, tables and figures; they use the library and a tracker they are given.
- `experiments.app`: the application: the config schema and checks, the runner that builds a run's objects from
  its config, sweeps, signals, the MLflow store.
- `experiments.report`: MLflow runs -> results/ (``python -m experiments.report``).

`experiments.errors.ConfigError` is shared by all three.
"""
