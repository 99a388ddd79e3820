# AdaptSLAM edge testbed. `make help` lists the targets.
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# Shared data root (read-only): traces, datasets, calibration. Override: make ... SHARED=/path
SHARED ?= $(abspath ..)/shared
export ADAPTSLAM_SHARED ?= $(SHARED)

TRACE    ?= foot1
TRACES   ?= $(TRACE)
SEQUENCE ?= V102
POLICY   ?= adaptslam
MODE     ?= stereo
PYTEST_ARGS ?=

.PHONY: help setup test unit lint bench clean run-trace images
help:  ## list targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed 's/:.*## /\t/' | column -t -s $$'\t'

$(STAMP): requirements.lock pyproject.toml scripts/setup.sh
	@PYTHON=$(PYTHON) VENV=$(VENV) scripts/setup.sh
	@touch $@

setup: $(STAMP)  ## create .venv and install the pinned stack (quick when done)

test: setup  ## the whole test suite (unit, property, integration, smoke)
	@scripts/run-tests.sh $(PYTEST_ARGS)

unit: setup  ## only the fast unit/property tests
	@$(BIN)/pytest -q -m "not integration and not netns and not docker and not slow" $(PYTEST_ARGS)

lint: setup  ## ruff
	@$(BIN)/ruff check .

bench: setup  ## benchmarks (print measured ratios)
	@for b in selection device sequences edge netem evaluation; do echo "== bench $$b"; $(BIN)/adaptslam bench $$b --json || exit 1; done

run-trace: setup  ## the main job: TRACE=foot1 SEQUENCE=V102 POLICY=adaptslam MODE=stereo
	@for t in $(TRACES); do scripts/run-trace.sh "$$t" "$(SEQUENCE)" "$(POLICY)" "$(MODE)" || exit 1; done

images: setup  ## container images (debootstrap base, wheelhouse, app/netem/eval); cached by content hash
	@scripts/build-images.sh >/dev/null

clean:  ## remove the venv and build artefacts (keeps data/ and results/)
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
