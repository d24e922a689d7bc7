#!/usr/bin/env bash
# `make reproduce`: every sweep of Experiments 1-3 (seeds 0-4 unless its line says otherwise), then results/.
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
START=$(date +%s)
trap 'echo "make reproduce: $(( $(date +%s) - START )) s of wall time"' EXIT
sweep() {   # one multirun, then its wall time
    local t0=$(date +%s)
    $PY run.py -m "$@" $LAUNCH
    echo "make reproduce: $* took $(( $(date +%s) - t0 )) s"
}

sweep +experiment=exp1                  # Table 4.3 (zeta sweep, GP model)
sweep +experiment=exp1_p                # Table 4.4 (p sweep, GP model)
sweep +experiment=exp1 model=oracle     # Table 4.3 with the true dynamics
sweep +experiment=exp1_episodic         # figure 4.6 and the explorer comparison
sweep +experiment=explore_pendulum      # the same protocol where the QP filter has authority
sweep +experiment=exp2                  # figures 4.7-4.10: model-free, lam = 0 and 0.05
sweep +experiment=exp2 task.shield=qp_filter seed=0,1,2  # policy shielded by the QP filter (3 seeds: a QP per step)
sweep +experiment=exp2_pendulum         # model-free reference on the pendulum (beyond the thesis)
sweep +experiment=exp3                  # figures 4.11-4.14: model-based, lam = 0 and 0.05
sweep +experiment=exp3_pendulum         # figures 4.15-4.16: model-based pendulum, lam = 0.1
$PY -m experiments.report
