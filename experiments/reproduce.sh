#!/usr/bin/env bash
# `make reproduce`: every sweep of Experiment 1, then results/ from the MLflow store.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
RESULTS="${SAFELEARN_ROOT:-.}/results"   # where experiments.report writes (paths.results)

# Before hours of sweeps: the report at the end must be able to write results/.
if ! { mkdir -p "$RESULTS" 2>/dev/null && probe=$(mktemp "$RESULTS/.write-check.XXXXXX" 2>/dev/null) && rm -f "$probe"; }; then
    echo "error: $RESULTS is not writable (make reproduce writes its tables and figures there)" >&2
    exit 2
fi
export OMP_NUM_THREADS=1   # two parallel jobs on two cores: one thread each
LAUNCH="hydra/launcher=joblib hydra.launcher.n_jobs=2"

$PY run.py -m +experiment=exp1 $LAUNCH                  # Table 4.3 (zeta sweep, GP model)
$PY run.py -m +experiment=exp1_p $LAUNCH                # Table 4.4 (p sweep, GP model)
$PY run.py -m +experiment=exp1 model=oracle $LAUNCH     # Table 4.3 with the true dynamics
$PY run.py -m +experiment=exp1_episodic $LAUNCH         # figure 4.6 and the explorer comparison
$PY run.py -m +experiment=explore_pendulum $LAUNCH       # the same protocol where the QP filter has authority
$PY -m experiments.report
