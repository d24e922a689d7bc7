# safelearn — the two commands a fresh machine needs are `make test` and `make reproduce`.
PY      := .venv/bin/python
PIP     := .venv/bin/pip
STAMP   := .venv/.installed

.PHONY: setup help test test-fast reproduce baselines bench ui ui-stop lint format clean clean-runs

setup: $(STAMP) ## create .venv from requirements.lock (torch 2.13.0 CPU) and install the project (make test does it too)

help: ## list the targets, one line each
	@awk -F ':.*## ' '/^[a-z-]+:.*## / { printf "  %-11s %s\n", $$1, $$2 }' $(firstword $(MAKEFILE_LIST))

# torch is pinned to the CPU build 2.13.0 in requirements.lock; an unpinned torch pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml requirements.lock
	python3 -m venv .venv
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -r requirements.lock
	$(PIP) install --quiet --no-deps -e .
	touch $(STAMP)

# Every test, slow and end-to-end ones included, on WORKERS xdist workers (the long ones start first: tests/conftest.py);
# loadgroup keeps a module's shared tracking server on one worker. test-fast leaves out the slow and e2e tests.
WORKERS ?= 2
test: $(STAMP) ## every test, slow and end-to-end ones included (WORKERS=2 xdist workers)
	$(PY) -m pytest -q -n $(WORKERS) --dist loadgroup

test-fast: $(STAMP) ## the tests without the slow and end-to-end ones
	$(PY) -m pytest -q -n $(WORKERS) --dist loadgroup -m "not slow and not e2e"

# SEEDS: the seeds of the policy-optimisation sweeps (Experiments 2-3); the default is the 5-seed protocol that
# results/ holds (18 minutes with the install on a fast 2-core machine, docs/operations.md); SEEDS=0,1,2 is a
# quicker look. Experiment 1 runs 0-4.
SEEDS ?= 0,1,2,3,4

reproduce: $(STAMP) ## every sweep of results/ and the report (SEEDS=0,1,2 for a quicker look; ~20-40 min)
	SEEDS=$(SEEDS) bash experiments/reproduce.sh

# The SB3 baselines (issues 16, 27), not part of `reproduce`: SAC and PPO x unconstrained/penalty/shielded x seeds
# 0-2 on the four systems in two jobs (one thread each), 35 min to 2 h on 2 cores; writes results/baselines.csv
# (+ .png) and its section of results/REPORT.md. Overrides: `make baselines ARGS="seeds=[0] systems=[pendulum]"`.
baselines: $(STAMP) ## the stable-baselines3 SAC and PPO baselines and their report section (35 min-2 h)
	OMP_NUM_THREADS=1 $(PY) -m experiments.baselines.train $(ARGS)
	$(PY) -m experiments.baselines.report

bench: $(STAMP) ## speed ratios (benchmarks/): run.py's answers against import torch, verify, QP, GP fit, iterations
	$(PY) -m benchmarks.cli
	$(PY) -m benchmarks.verify
	$(PY) -m benchmarks.qp_filter
	$(PY) -m benchmarks.gp_fit --against
	$(PY) -m benchmarks.iterations

# The MLflow UI on run.py's store (docs/operations.md): in the foreground, Ctrl-C stops it and every process it
# started; ui-stop stops one started elsewhere. UI_PORT=5001 picks another port.
UI_PORT ?= 5000
ui: $(STAMP) ## the MLflow UI on the store at http://127.0.0.1:5000 (UI_PORT=...), in the foreground; Ctrl-C stops it
	UI_PORT=$(UI_PORT) PY=$(PY) bash experiments/ui.sh

ui-stop: ## stop the MLflow UI of a `make ui` running elsewhere, with every process it started
	bash experiments/ui.sh stop

lint: $(STAMP) ## ruff check and ruff format --check
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

format: $(STAMP) ## ruff format and ruff check --fix
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .

# The tracked runs (mlflow.db, mlartifacts/) survive `clean`; `clean-runs` deletes every one of them.
clean: ## delete the virtualenv and Hydra's output folders (the tracked runs stay)
	rm -rf .venv outputs multirun .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

clean-runs: ## delete the MLflow store: mlflow.db and mlartifacts/, every tracked run
	rm -rf mlflow.db mlflow.db.lock mlflow.db-journal mlartifacts
