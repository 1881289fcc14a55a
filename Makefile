# Quick start: `make demo` runs the main job, `make test` runs the tests. Each sets itself up from a fresh clone.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev

# The second interpreter CI tests (Ubuntu 24.04's, where ROS 2 Jazzy runs): the newest 3.12 under pyenv's root (its
# shim is not used), or PYTHON312=/path/to/python3.12.
PYENV_ROOT ?= $(shell pyenv root 2>/dev/null || echo $$HOME/.pyenv)
PYTHON312 ?= $(lastword $(sort $(wildcard $(PYENV_ROOT)/versions/3.12*/bin/python3.12)))

.PHONY: demo test test-not-sim test-threads test-py312 lint bench container-smoke wheel clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[dev,train,server,client,sim]'
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m sim_clients.demo

test: $(STAMP)
	$(PY) -m ruff check .
	$(VENV)/bin/hadolint Dockerfile
	$(PY) -m pytest -q

# The tests that step no simulator (the part of the suite the second interpreter runs).
test-not-sim: $(STAMP)
	$(PY) -m pytest -q -m "not sim"

# Python 3.12 as a second pass in its own venv (.venv312): the closed-loop demo, then the tests that step no simulator.
test-py312:
	@test -n "$(PYTHON312)" || { echo "no Python 3.12 under $(PYENV_ROOT)/versions: set PYTHON312=/path/to/python3.12"; exit 2; }
	$(MAKE) demo test-not-sim PYTHON=$(PYTHON312) VENV=.venv312

# The tests that assert on training or adaptation outcomes, at another thread count (another order of float sums).
test-threads: $(STAMP)
	DMIL_TEST_THREADS=2 $(PY) -m pytest -q -m outcome

lint: $(STAMP)
	$(PY) -m ruff check .
	$(VENV)/bin/hadolint Dockerfile

bench: $(STAMP)
	$(PY) benchmarks/meta_step.py

container-smoke: $(STAMP)
	scripts/container-smoke.sh

# A wheel of the package in dist/ (for a machine without this checkout: pip install dist/dmil_deploy-*.whl[client]).
# Needs only $(PYTHON) with pip; the bundles are not in it (copy bundles/ beside it for dmil-server).
wheel:
	$(PYTHON) -m pip wheel --no-deps --wheel-dir dist .

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .ruff_cache
