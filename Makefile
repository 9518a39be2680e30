VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# OpenMP threads sleep while they wait: spinning ones lose their core on a shared machine
# (immp_core/openmp.py, benchmarks/bench_waits.py); the immp command and tests/conftest.py
# set the same.
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: setup run test lint bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,sim]'
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(VENV)/bin/immp quickstart

test: $(STAMP)
	$(VENV)/bin/ruff check immp_core service tests benchmarks
	$(VENV)/bin/mypy
	$(VENV)/bin/pytest

lint: $(STAMP)
	$(VENV)/bin/ruff check immp_core service tests benchmarks
	$(VENV)/bin/ruff format --check immp_core service tests benchmarks
	$(VENV)/bin/mypy

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .cache .pytest_cache .mypy_cache .ruff_cache
