#!/usr/bin/env bash
# `make reproduce`: every sweep of Experiments 1-3, then results/.
#
# Experiment 1 runs over seeds 0-4; the policy-optimisation sweeps of Experiments 2-3 over SEEDS (default
# 0,1,2,3,4, the protocol results/ holds; SEEDS=0,1,2 is a quicker look), and the shielded sweep keeps its 3 seeds
# either way (a QP per step). The sweeps run in two lanes side by side, one job at a time each (two processes on
# two cores), which take them from one queue, longest first; each lane logs to its own file and the terminal
# shows when each sweep starts and ends.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
ROOT="${SAFELEARN_ROOT:-.}"
RESULTS="$ROOT/results"   # where experiments.report writes (paths.results)
SEEDS=${SEEDS:-0,1,2,3,4}

# Before hours of sweeps: the report at the end must be able to write results/.
if ! { mkdir -p "$RESULTS" 2>/dev/null && probe=$(mktemp "$RESULTS/.write-check.XXXXXX" 2>/dev/null) && rm -f "$probe"; }; then
    echo "error: $RESULTS is not writable (make reproduce writes its tables and figures there)" >&2
    exit 2
fi
if ! [[ $SEEDS =~ ^[0-9]+(,[0-9]+)*$ ]]; then
    echo "error: SEEDS must be a comma-separated list of seeds, e.g. 0,1,2; got '$SEEDS'" >&2
    exit 2
fi
LOGS="$ROOT/multirun/reproduce-$(date +%Y-%m-%d_%H-%M-%S)"
mkdir -p "$LOGS"
export OMP_NUM_THREADS=1   # two lanes on two cores: one thread each
START=$(date +%s)
echo "make reproduce: Experiment 1 over seeds 0-4, Experiments 2-3 over seeds $SEEDS"
trap 'echo "make reproduce: $(( $(date +%s) - START )) s of wall time"' EXIT

sweep() {   # one multirun in the lane's log; its start and wall time on the terminal
    local t0 log="$LOGS/$LANE.log"
    t0=$(date +%s)
    echo "make reproduce [$LANE]: python run.py -m $* (log: $log)"
    if ! $PY run.py -m "$@" >>"$log" 2>&1; then
        echo "make reproduce [$LANE]: $* failed; see $log" >&2
        return 1
    fi
    echo "make reproduce [$LANE]: $* took $(( $(date +%s) - t0 )) s"
}

# Every sweep, longest first (their measured wall times, docs/operations.md): two lanes take the next one
# whenever they are free, so they end within about one short sweep of each other whatever a machine's speed.
SWEEPS=(
    "+experiment=exp3_quadrotor_cma seed=$SEEDS"  # the planar quadrotor, two inputs, with CMA-ES (beyond the thesis)
    "+experiment=exp3_cartpole_cma seed=$SEEDS"   # the cart-pole, four barriers, with CMA-ES (beyond the thesis)
    "+experiment=exp3_pendulum_cma seed=$SEEDS"   # model-based pendulum with CMA-ES policy search (beyond the thesis)
    "+experiment=exp3 seed=$SEEDS"                # figures 4.11-4.14: model-based, lam = 0 and 0.05
    "+experiment=exp3_cma seed=$SEEDS"            # Mountain Car with CMA-ES policy search (beyond the thesis)
    "+experiment=exp3_pendulum seed=$SEEDS"       # figures 4.15-4.16: model-based pendulum, lam = 0.1
    "+experiment=explore_quadrotor"               # the explorer comparison on the quadrotor, the filter as one SOCP
    "+experiment=exp2 seed=$SEEDS"                # figures 4.7-4.10: model-free, lam = 0 and 0.05
    "+experiment=exp2_pendulum seed=$SEEDS"       # model-free reference on the pendulum (beyond the thesis)
    "+experiment=exp1_cartpole"                   # Table 4.3's zeta sweep on the cart-pole
    "+experiment=exp2_shield"                     # the policy shielded by the QP filter (beyond the thesis), seeds 0-2
    "+experiment=explore_cartpole"                # the explorer comparison on the cart-pole, four barriers
    "+experiment=exp1_quadrotor"                  # Table 4.3's zeta sweep on the quadrotor
    "+experiment=exp1_episodic"                   # figure 4.6 and the explorer comparison
    "+experiment=explore_pendulum"                # the explorer comparison where the QP filter has authority
    "+experiment=exp1"                            # Table 4.3 (zeta sweep, GP model)
    "+experiment=exp1_oracle"                     # Table 4.3 with the true dynamics
    "+experiment=exp1_p"                          # Table 4.4 (p sweep, GP model)
)
QUEUE="$LOGS/next"   # the index of the next sweep no lane has taken, under flock
echo 0 >"$QUEUE"

take() {   # prints the index of the next sweep and moves the queue on; fails when every sweep is taken
    local i
    {
        flock 9
        i=$(<"$QUEUE")
        echo $((i + 1)) >"$QUEUE"
    } 9>"$QUEUE.lock"
    ((i < ${#SWEEPS[@]})) && echo "$i"
}

lane() {   # the sweeps this lane takes from the queue, one at a time, until none is left
    LANE=$1
    local i
    while i=$(take); do
        # shellcheck disable=SC2086  # a sweep's overrides are separate words
        sweep ${SWEEPS[$i]} || return 1
    done
}

# Each lane in its own process group (set -m), so that an interrupt ends both: their runs end KILLED.
set -m
lane a & A=$!
lane b & B=$!
set +m
stop() { kill -TERM -- "-$A" "-$B" 2>/dev/null || true; wait || true; }
trap 'echo "make reproduce: interrupted; stopping both lanes" >&2; stop; exit 130' INT TERM
status=0
wait -n || status=$?                          # the first lane to end ...
(( status )) || wait -n || status=$?          # ... and the other
if (( status )); then                         # a failed lane stops the other: no report from part of the sweeps
    stop
    echo "make reproduce: a sweep failed; results/ left as it was" >&2
    exit 1
fi
$PY -m experiments.report
