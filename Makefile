# Two commands (see README):
#   make demo   - set up a virtualenv and run the main job
#   make test   - set up a virtualenv and run lint, type check and every test
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo demo-batch test lint typecheck bench clean

# Real firmware for tests/sitl (README "SITL tests"): ../shared/sitl/ when it exists. A user's
# own FTS_PX4_SITL / FTS_ARDUPILOT_SITL (paths to the launch scripts) win; without either, the
# SITL tests are skipped with the reason.
SITL_DIR ?= $(abspath ../shared/sitl)
ifneq ($(wildcard $(SITL_DIR)/px4-sitl),)
export FTS_PX4_SITL ?= $(SITL_DIR)/px4-sitl
endif
ifneq ($(wildcard $(SITL_DIR)/arducopter-sitl),)
export FTS_ARDUPILOT_SITL ?= $(SITL_DIR)/arducopter-sitl
endif

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/fts-swarm config/scenarios/demo-6.yaml --out runs/demo

# the batch simulator's quick demo (no MAVLink, no Zenoh)
demo-batch: $(STAMP)
	$(BIN)/fts-scenario run config/scenarios/cross-4.yaml --out runs/demo-batch

lint: $(STAMP)
	$(BIN)/ruff check guidance sim_bridge tests tools
	$(BIN)/ruff format --check guidance sim_bridge tests tools

typecheck: $(STAMP)
	$(BIN)/mypy

# two workers (tests/conftest.py: one group per module, real SITL in one group); the slowest
# tests listed at the end
PYTEST_WORKERS ?= 2
test: lint typecheck
	$(BIN)/pytest -q -n $(PYTEST_WORKERS) --dist loadgroup --durations=25

bench: $(STAMP)
	$(BIN)/fts-bench

clean:
	rm -rf $(VENV) .mypy_cache .pytest_cache .ruff_cache runs
