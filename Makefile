# The two commands of the README. Each creates .venv and installs what it needs on first use.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test benchmarks lint

# torch goes in first, on its own: pinned to the CPU build that lies on these machines' disk,
# so that pip does not pull a multi-GB CUDA build while resolving the project.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	MPLBACKEND=Agg $(PY) -m metadreamer_rl.demo

# Two pytest-xdist workers, one per core of the CI machine; each test file runs whole on one
# worker, so its module fixtures (the learning runs) are built once. The slowest setups and
# tests are listed at the end, to see where CI's time goes.
test: $(STAMP)
	$(PY) -m ruff check src tests benchmarks recipes
	$(PY) -m ruff format --check src tests benchmarks recipes
	MPLBACKEND=Agg $(PY) -m pytest -q -n 2 --dist loadfile --durations=25

benchmarks: $(STAMP)
	$(PY) -m pytest benchmarks/test_env_throughput.py --benchmark-json docs/benchmarks/env_throughput.json
	$(PY) -m pytest benchmarks/test_metadreamer_speed.py --torch-threads 1 --benchmark-json docs/benchmarks/metadreamer_speed.json
	$(PY) -m pytest benchmarks/test_highway_throughput.py --torch-threads 1 --benchmark-json docs/benchmarks/highway_throughput.json
	$(PY) -m pytest benchmarks/test_baseline_budget.py --torch-threads 1 --benchmark-json docs/benchmarks/baseline_budget.json
	$(PY) -m pytest benchmarks/test_walker_throughput.py --torch-threads 1 --benchmark-json docs/benchmarks/walker_throughput.json
	$(PY) -m pytest benchmarks/test_replay_speed.py --torch-threads 1 --benchmark-json docs/benchmarks/replay_sampling.json
	$(PY) -m pytest benchmarks/test_rollout_overhead.py --torch-threads 1 --benchmark-json docs/benchmarks/rollout_overhead.json
	$(PY) -m pytest benchmarks/test_real_workers.py --torch-threads 1 --benchmark-json docs/benchmarks/real_workers.json
	$(PY) -m pytest benchmarks/test_relabel_cost.py --torch-threads 1 --benchmark-json docs/benchmarks/relabel_cost.json
	$(PY) -m pytest benchmarks/test_iteration_profile.py --torch-threads 1 --benchmark-json docs/benchmarks/iteration_profile.json
	$(PY) benchmarks/report.py docs/benchmarks/*.json
