# Two entry points (README Quickstart): `make run` and `make test`.
# Both work on a fresh machine with only python3 and make: they create .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
BASE_STAMP := $(VENV)/.installed-base
DEV_STAMP  := $(VENV)/.installed-dev

.PHONY: run test test-fast test-kernel-paths data train eval bench mutation sweep-tiny soak clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --quiet --upgrade pip

# Base install: the runtime's dependencies only (no torch).
$(BASE_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --quiet -e .
	touch $@

# Everything the suite needs: training (torch CPU), tests, Ray Tune for cf-sweep's tests and SUMO for cf-ring's
# (the base install stays free of Ray and torch).
$(DEV_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --quiet -e '.[train,test,sweep,sumo]'
	touch $@ $(BASE_STAMP)

# The main job, on the base install (no torch): fetch the NGSIM events (skipped when
# already verified; offline it says so and goes on), then run the shipped controller
# closed loop over every event (or, without the data, over the bundled scenarios),
# print the summary and write a Rerun recording (path printed) and runs/runtime.json.
run: $(BASE_STAMP)
	-$(BIN)/cf-data download
	$(BIN)/cf-runtime --source replay --json runs/runtime.json

# The suite under coverage, its subprocesses included; then the floors (docs/testing.md).
test: $(DEV_STAMP)
	$(BIN)/python -m coverage erase
	$(BIN)/python -m coverage run -m pytest -q
	$(BIN)/python -m coverage combine -q && $(BIN)/python tests/coverage_floor.py

# The suite alone, without coverage (about 1.5x faster: docs/testing.md).
test-fast: $(DEV_STAMP)
	$(BIN)/python -m pytest -q

# The bit-exact tests again on another CPU kernel path: torch's generic (unvectorised) ATen kernels
# and MKL's COMPATIBLE branch, where `make test` ran the machine's own (AVX-512 or AVX2, MKL AUTO).
# An equality that holds on one path only fails here (docs/reproducibility.md; .ci/run runs both).
KERNEL_PATH_ENV := ATEN_CPU_CAPABILITY=default MKL_CBWR=COMPATIBLE
test-kernel-paths: $(DEV_STAMP)
	$(KERNEL_PATH_ENV) $(BIN)/python -m pytest -q -m bitexact

data: $(BASE_STAMP)
	$(BIN)/cf-data download

# Train the shipped models' recipes: the default preset, 5 seeds x (the paper's reward + 3 personalities),
# one population in lockstep (the default model; docs/training.md has its wall time on 2 cores), then the
# string-stable preset's 10 relaxed agents, and its 10 standard and 10 aggressive agents with the actor's
# closing-speed brake (the three personality models; docs/string-stability.md).
train: $(DEV_STAMP)
	$(BIN)/cf-train --preset default --out runs/final --seed 1 2 3 4 5 --personality paper relaxed standard aggressive
	$(BIN)/cf-train --preset string-stable --out runs/relaxed-string --seed 31 32 33 34 35 36 37 38 39 40 --personality relaxed
	$(BIN)/cf-train --preset string-stable --out runs/standard-brake --seed 41 42 43 44 45 46 47 48 49 50 \
		--personality standard --closing-brake-gain-per-s 3
	$(BIN)/cf-train --preset string-stable --out runs/aggressive-brake --seed 41 42 43 44 45 46 47 48 49 50 \
		--personality aggressive --closing-brake-gain-per-s 3

# The paper's comparison on the test split: DDPG, classical controllers, humans.
eval: $(DEV_STAMP)
	$(BIN)/cf-eval --json runs/eval/test.json --figures runs/eval --report runs/eval/report.md

# The tiny sweep of the tests (4 trials, seconds each) on a local Ray.
sweep-tiny: $(DEV_STAMP)
	$(BIN)/cf-sweep --config examples/sweep-tiny.yaml --out runs/sweep-tiny

# Benchmarks (figures and ratios, never part of the tests); cf-bench train needs .[bench].
bench: $(DEV_STAMP)
	$(BIN)/python -m pip install --quiet --quiet -e '.[train,test,bench]'
	$(BIN)/cf-bench inference --json runs/bench_inference.json
	$(BIN)/cf-bench runtime --json runs/bench_runtime.json
	$(BIN)/cf-bench train --json runs/bench_train.json
	$(BIN)/cf-bench memory --json runs/bench_memory.json
	$(BIN)/cf-bench c --json runs/bench_c.json

# Mutants of the safety core against each module's own tests; lists every survivor (docs/testing.md).
mutation: $(DEV_STAMP)
	nice $(BIN)/cf-bench mutation --json runs/bench_mutation.json

# One hour of simulated driving over the CAN path, as fast as possible (36,000 steps, about
# half a minute): exits non-zero on a missed step or more than 1 MiB of memory growth after
# warm-up. `cf-bench soak` without --steps drives 24 h (864,000 steps).
soak: $(BASE_STAMP)
	$(BIN)/cf-bench soak --steps 36000 --json runs/soak.json

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis .coverage .coverage.*
