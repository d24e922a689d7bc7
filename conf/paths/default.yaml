# Every folder the runner writes, relative to the directory run.py is started from (the project root).
root: ${oc.env:SAFELEARN_ROOT,.}
mlflow_db: ${.root}/mlflow.db          # embedded sqlite store (the default tracking backend)
artifacts: null                        # artifact root of experiments created in an sqlite store; null: mlartifacts/
                                       # beside the database (${.root}/mlartifacts for the embedded store)
results: ${.root}/results              # curated outputs of `make reproduce` (committed)
outputs: ${.root}/outputs              # hydra run dirs (logs, resolved configs)
multirun: ${.root}/multirun            # hydra sweep dirs
