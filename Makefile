# safelearn — the two commands a fresh machine needs are `make test` and `make reproduce`.
PY      := .venv/bin/python
PIP     := .venv/bin/pip
STAMP   := .venv/.installed

.PHONY: setup test test-fast reproduce baselines bench lint format clean clean-runs

setup: $(STAMP)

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
test: $(STAMP)
	$(PY) -m pytest -q -n $(WORKERS) --dist loadgroup

test-fast: $(STAMP)
	$(PY) -m pytest -q -n $(WORKERS) --dist loadgroup -m "not slow and not e2e"

# SEEDS: the seeds of the policy-optimisation sweeps (Experiments 2-3); the default is the 5-seed protocol that
# results/ holds (24-26 minutes on 2 cores, docs/operations.md); SEEDS=0,1,2 is a quicker look. Experiment 1 runs 0-4.
SEEDS ?= 0,1,2,3,4

reproduce: $(STAMP)
	SEEDS=$(SEEDS) bash experiments/reproduce.sh

# The SB3 baselines (issue 16), not part of `reproduce`: SAC and PPO x unconstrained/penalty x seeds 0-2 on both
# systems in two jobs (one thread each), ~45 minutes on 2 cores; writes results/baselines.csv (+ .png) and its
# section of results/REPORT.md. Overrides: `make baselines ARGS="seeds=[0] systems=[pendulum]"`.
baselines: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m experiments.baselines.train $(ARGS)
	$(PY) -m experiments.baselines.report

bench: $(STAMP)
	$(PY) -m benchmarks.verify
	$(PY) -m benchmarks.qp_filter
	$(PY) -m benchmarks.gp_fit --against
	$(PY) -m benchmarks.iterations

lint: $(STAMP)
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .

format: $(STAMP)
	.venv/bin/ruff format .
	.venv/bin/ruff check --fix .

# The tracked runs (mlflow.db, mlartifacts/) survive `clean`; `clean-runs` deletes every one of them.
clean:
	rm -rf .venv outputs multirun .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -exec rm -rf {} +

clean-runs:
	rm -rf mlflow.db mlflow.db.lock mlflow.db-journal mlartifacts
