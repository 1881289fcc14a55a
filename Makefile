# Quick start: `make demo` runs the main job, `make test` runs the tests. Each sets itself up from a fresh clone.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev

.PHONY: demo test test-threads lint bench container-smoke clean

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

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
