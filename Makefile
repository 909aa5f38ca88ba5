# The README's two commands: `make demo` and `make test`. Everything else is a helper.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: install demo test test-fast lint bench bench-quick bench-detection bench-detection-quick services browser clean

# torch first: the pinned CPU wheel, so nothing pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/python -m bench.demo

services:
	bash scripts/services.sh

# Debian's chromium for the review-page tests (apt, only when missing).
browser:
	bash scripts/browser.sh

test: install services browser
	$(BIN)/python -m pytest -q

test-fast: install services
	$(BIN)/python -m pytest -q -m "not slow"

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy models
	$(BIN)/mypy app worker bench

bench-quick: install
	$(BIN)/python -m bench.run --quick

bench: install
	$(BIN)/python -m bench.run

# The detection protocol (docs/DETECTION.md); WORLD_SEED=N reruns it on another world.
WORLD_SEED ?= 7
bench-detection: install
	$(BIN)/python -m bench.detection --world-seed $(WORLD_SEED)

bench-detection-quick: install
	$(BIN)/python -m bench.detection --quick --world-seed $(WORLD_SEED)

clean:
	rm -rf $(VENV) concord-data demo-data demo-report.json
