# Two commands do everything on a fresh clone with Python 3 and make:
#   make demo   creates .venv, installs ldvtool and runs the main job on the example rig
#   make test   same environment; runs ruff, mypy and the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint typecheck unit bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/ldvtool measure -c calib_data/paper_rig.yaml --duration 5

lint: $(STAMP)
	$(BIN)/ruff check ldvtool tests benchmarks calib_data
	$(BIN)/ruff format --check ldvtool tests benchmarks calib_data

typecheck: $(STAMP)
	$(BIN)/mypy

unit: $(STAMP)
	$(BIN)/python -m pytest

test: lint typecheck unit

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
