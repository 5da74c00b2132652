# drivelab: `make up` starts the server with one simulated car; `make test` runs lint, types and tests.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
# torch: this pin takes the CPU wheel where one lies on disk (pip's find-links); override for other machines,
# e.g. `make up TORCH_SPEC="torch"` or with your own index options in PIP_EXTRA_INDEX_URL.
TORCH_SPEC ?= torch==2.13.0
HOST ?= 127.0.0.1
PORT ?= 8000
# pip prints each package as it downloads and installs it (a first run takes a minute or two); PIP_FLAGS=-q
# silences it.
PIP_FLAGS ?=

.PHONY: up test lint typecheck pytest bench-quick sim-docs clean chromium postgres

$(BIN)/python:
	@echo "==> [1/3] creating $(VENV) with $(PY) and upgrading pip"
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip setuptools wheel

# Install torch only where none is present, so a user's own torch build is kept.
$(VENV)/.torch: $(BIN)/python
	@$(BIN)/python -c "import torch" 2>/dev/null || { \
	  echo "==> [2/3] installing $(TORCH_SPEC) (the largest download of the first run)"; \
	  $(BIN)/python -m pip install $(PIP_FLAGS) "$(TORCH_SPEC)"; }
	@touch $@

$(VENV)/.installed: pyproject.toml $(VENV)/.torch
	@echo "==> [3/3] installing drivelab and its dependencies into $(VENV)"
	$(BIN)/python -m pip install $(PIP_FLAGS) -e ".[dev]"
	@touch $@
	@echo "==> installed; later runs start at once"

up: $(VENV)/.installed
	$(BIN)/drivelab up --host $(HOST) --port $(PORT)

chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else echo "chromium missing: run 'sudo apt-get install -y chromium' (browser tests need it)"; exit 1; fi; }

PY_DIRS := drivelab car_agent server trainer study tests benchmarks

# donkeycar's own tub reader checks our tub export; its wheel pins numpy<2, so it is fetched without
# dependencies and the test loads only its tub modules.
DONKEY_WHEEL := $(VENV)/peers/donkeycar-5.3.0-py3-none-any.whl
$(DONKEY_WHEEL): $(BIN)/python
	$(BIN)/python -m pip download --quiet --no-deps donkeycar==5.3.0 -d $(VENV)/peers

# The PostgreSQL test runs a throwaway cluster; Debian's server package provides initdb and pg_ctl.
postgres:
	@command -v initdb >/dev/null 2>&1 || ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null; \
	  else echo "PostgreSQL missing: run 'sudo apt-get install -y postgresql' (one integration test needs it)"; exit 1; fi; }

lint: $(VENV)/.installed
	$(BIN)/ruff check $(PY_DIRS)
	$(BIN)/ruff format --check $(PY_DIRS)

typecheck: $(VENV)/.installed
	$(BIN)/mypy

# pytest exits 5 when it collects nothing: that must fail, so it is not mapped to success.
# Serial by default: several tests hold timing bounds (heartbeat gaps, watchdog trips, stall aborts) measured
# with the machine to themselves. PYTEST_WORKERS=2 runs two workers (pytest-xdist), each file's tests together
# on one (--dist loadfile: module fixtures and in-file order as in a serial run): integration + browser took
# 356 s on 2 workers against 588 s serially on the 2-core development machine.
PYTEST_WORKERS ?= 0
pytest: $(VENV)/.installed $(DONKEY_WHEEL) chromium postgres
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile

test: lint typecheck pytest

bench-quick: $(VENV)/.installed
	for b in benchmarks/*.py; do $(BIN)/python $$b --quick || exit 1; done

# Regenerate every measured table and figure of docs/sim.md and docs/tracks.md (a few minutes).
sim-docs: $(VENV)/.installed
	$(BIN)/python -m drivelab.sim.docgen
	$(BIN)/python -m drivelab.sim.track_plot

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache
