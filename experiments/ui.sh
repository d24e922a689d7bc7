#!/usr/bin/env bash
# make ui: the MLflow UI on run.py's store, in the foreground; Ctrl-C stops it with every process it started.
# make ui-stop (`bash experiments/ui.sh stop`): stop the UI started by `make ui` elsewhere (another terminal, `&`).
#
# The store is run.py's (MLFLOW_TRACKING_URI, else mlflow.db in SAFELEARN_ROOT or the project directory), created
# and migrated first under its lock: a UI migrating a fresh store while a run does would corrupt it. The UI runs in
# a session of its own with one worker, and without MLflow's job executor (MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false:
# these runs use no MLflow jobs, and its huey_consumer processes start sessions of their own, which stopping the UI
# by its PID leaves behind); stopping sends SIGTERM to the UI's whole process group, SIGKILL after 20 s.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
HOME_DIR="${SAFELEARN_ROOT:-$ROOT}"
PY="${PY:-$ROOT/.venv/bin/python}"
MLFLOW="${MLFLOW:-$(dirname "$PY")/mlflow}"
PIDFILE="$HOME_DIR/mlflow-ui.pid"   # the UI's process group, while it runs
PORT="${UI_PORT:-5000}"

stop_group() {
    local pgid=$1
    kill -TERM -- "-$pgid" 2>/dev/null || return 0
    for _ in $(seq 100); do
        kill -0 -- "-$pgid" 2>/dev/null || return 0
        sleep 0.2
    done
    kill -KILL -- "-$pgid" 2>/dev/null || true
}

if [[ "${1:-}" == "stop" ]]; then
    if [[ ! -f "$PIDFILE" ]]; then
        echo "no MLflow UI of make ui is running ($PIDFILE does not exist)"
        exit 0
    fi
    pgid="$(cat "$PIDFILE")"
    stop_group "$pgid"
    rm -f "$PIDFILE"
    echo "stopped the MLflow UI (process group $pgid)"
    exit 0
fi

if [[ -f "$PIDFILE" ]] && kill -0 -- "-$(cat "$PIDFILE")" 2>/dev/null; then
    echo "error: the MLflow UI of make ui is running already (process group $(cat "$PIDFILE")): make ui-stop" >&2
    exit 2
fi
URI="${MLFLOW_TRACKING_URI:-sqlite:///$HOME_DIR/mlflow.db}"
if [[ "$URI" == http:* || "$URI" == https:* ]]; then
    echo "the store is the tracking server $URI: its UI is that address"
    exit 0
fi
cd "$ROOT"
"$PY" -c '
import sys
from experiments.app import store
try:
    store.open_store(sys.argv[1])
except store.StoreError as error:
    sys.exit(f"error: {error}")
' "$URI" || exit 2

MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false setsid "$MLFLOW" ui --backend-store-uri "$URI" \
    --host 127.0.0.1 --port "$PORT" --workers 1 &
pgid=$!  # setsid made the UI the leader of its own session and process group
echo "$pgid" > "$PIDFILE"
trap 'stop_group "$pgid"; rm -f "$PIDFILE"' EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
echo "MLflow UI on $URI at http://127.0.0.1:$PORT (Ctrl-C here, or make ui-stop, stops it)"
wait "$pgid" || true
