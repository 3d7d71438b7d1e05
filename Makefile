# make demo: set up .venv and run the main job. make test: set up .venv and run the checks.
# make test-fast: the tests not marked slow (a few minutes; no lint).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= runs/demo

.PHONY: setup demo test test-fast lint clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

# The whole system on one machine: embedded Zenoh learner + 2 workers, policy server, sim UR5 client.
demo: $(STAMP)
	$(BIN)/python scripts/demo.py --out $(DEMO_OUT)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

test: lint
	$(BIN)/pytest

test-fast: $(STAMP)
	$(BIN)/pytest -m "not slow"

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
