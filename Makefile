# Two entry points (README Quickstart): `make run` and `make test`.
# Both work on a fresh machine with only python3 and make: they create .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
BASE_STAMP := $(VENV)/.installed-base
DEV_STAMP  := $(VENV)/.installed-dev

.PHONY: run test data bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# Base install: the runtime's dependencies only (no torch).
$(BASE_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

# Everything the suite needs: training (torch CPU), tests.
$(DEV_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[train,test]'
	touch $@ $(BASE_STAMP)

# The main job: fetch the NGSIM events (skipped when already verified), then calibrate
# the reward constants on them and score the human drivers.
run: $(DEV_STAMP)
	$(BIN)/cf-data download
	$(BIN)/cf-calibrate --json runs/calibration.json

test: $(DEV_STAMP)
	$(BIN)/python -m pytest -q

data: $(BASE_STAMP)
	$(BIN)/cf-data download

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis
