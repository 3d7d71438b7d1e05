# make demo: set up .venv and run the main job. make test: set up .venv and run the checks.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO_OUT ?= runs/demo

.PHONY: setup demo test lint clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/deictic train --task grid-disk-5 --algo deictic --episodes 500 --seed 0 --out $(DEMO_OUT)
	$(BIN)/deictic eval --checkpoint $(DEMO_OUT)/checkpoint.safetensors --task grid-disk-5 --episodes 200
	@echo "learning curve: $(DEMO_OUT)/curve.png, metrics: $(DEMO_OUT)/metrics.csv"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

test: lint
	$(BIN)/pytest

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
