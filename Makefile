# Set-up and the two jobs a new clone needs. `make mission` flies the default mission on the
# embedded simulator; `make test` runs the test suite. Both create .venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup mission test
setup: $(VENV)/.installed

# torch first, pinned to the CPU wheel lying on this disk: the project's own requirement is a
# range (GPU servers need CUDA builds), and an unpinned resolve could pull a multi-GB CUDA build.
$(VENV)/.installed: pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[all,dev]'
	touch $@

mission: setup
	$(BIN)/flightapp mission "land on the red truck"

# Two workers where there are two cores: one flies the real-time MAVLink tests (tests/conftest.py groups
# them), the other runs the lockstep and training tests beside it; on one core (or TEST_WORKERS=0)
# everything runs in this one process, so nothing competes with the real-time flights. The ten slowest
# tests are listed at the end, to keep an eye on the suite's time.
TEST_WORKERS ?= $(shell [ "$$(nproc 2>/dev/null || echo 1)" -ge 2 ] && echo 2 || echo 0)

# lint-imports checks the import rules in pyproject.toml ([tool.importlinter]) before any test runs.
test: setup
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup --durations=10
