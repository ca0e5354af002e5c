# Every target creates .venv and installs what it needs, so each works on a fresh clone.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check -q

.PHONY: setup setup-runtime serve test test-fast lint format openapi bench container-test clean

$(VENV)/bin/python:
	$(PYTHON) -m venv $(VENV)

# Runtime only: what `make serve` and the container need (no torch).
$(VENV)/.setup-runtime: pyproject.toml | $(VENV)/bin/python
	$(PIP) install -e .
	touch $@

# Everything: runtime, export (torch==2.13.0, CPU build) and dev tools.
$(VENV)/.setup-dev: pyproject.toml | $(VENV)/bin/python
	$(PIP) install -e '.[export,dev]'
	touch $(VENV)/.setup-runtime $@

setup-runtime: $(VENV)/.setup-runtime
setup: $(VENV)/.setup-dev

serve: $(VENV)/.setup-runtime
	$(PY) -m service

test: $(VENV)/.setup-dev
	$(PY) -m pytest -q

test-fast: $(VENV)/.setup-dev
	$(PY) -m pytest -q -m "not slow"

lint: $(VENV)/.setup-dev
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy service vitapes_bundle bench

format: $(VENV)/.setup-dev
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

openapi: $(VENV)/.setup-runtime
	$(PY) -m service.openapi_dump openapi.json

bench: $(VENV)/.setup-dev
	test -d data/bench || $(PY) -m model_export synth --out data/bench --n 64 --seed 7
	$(PY) -m bench.engine --bundle models/vitapes-tag-synth --images data/bench --out out/bench

container-test: $(VENV)/.setup-dev
	bash docker/container_test.sh

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache out
