# Each target creates or refreshes .venv (re-installing when pyproject.toml changes). `make run`
# installs what running needs (the `run` extra: the daemon, the compiled law, recordings, the live
# view); the other targets add the test tools, the study's figures, benchmarks (the `all` extra).
PYTHON    ?= python3
VENV      ?= .venv
BIN       := $(VENV)/bin
RUN_STAMP := $(VENV)/.run-stamp
STAMP     := $(VENV)/.installed-stamp

.PHONY: run test lint fuzz bench clean

$(RUN_STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[run]'
	touch $(RUN_STAMP)

$(STAMP): $(RUN_STAMP)
	$(BIN)/python -m pip install --quiet -e '.[all]'
	touch $(STAMP)

run: $(RUN_STAMP)
	$(BIN)/cdr-rt run

# The checked habits (pyproject's [tool.ruff] and [tool.mypy]) before the tests: fail fast.
LINT_PATHS := cdr_rt drivers sim_bus tests scripts

lint: $(STAMP)
	$(BIN)/ruff check $(LINT_PATHS)
	$(BIN)/mypy

# Two passes: the lockstep tests (simulated time: deterministic whatever else runs) on every core
# (pytest-xdist), then the wall-clock tests (marker `realtime`) alone, so that no test of timing
# shares the machine with another test.
test: lint
	$(BIN)/python -m pytest -q -m "not realtime" -n auto
	$(BIN)/python -m pytest -q -m realtime

# The wide random search of the property-based tests (fresh examples, 20x as many); a failure it
# finds is fixed and added to the test as an @example, so `make test` replays it from then on.
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=fuzz $(BIN)/python -m pytest -q -m property

bench: $(STAMP)
	$(BIN)/cdr-rt bench

clean:
	rm -rf $(VENV) build *.egg-info
