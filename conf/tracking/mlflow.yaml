# MLflow tracking. uri: null -> $MLFLOW_TRACKING_URI, else the embedded sqlite store ${paths.mlflow_db}.
# A tracking server works the same way: tracking.uri=http://host:5000
uri: null
experiment: ${task.name}
run_name: null
resume: true   # a multirun job whose config and code match a FINISHED run copies it instead of recomputing
