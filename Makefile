# Set-up and the two entry points of the README. Only python3.11 is assumed.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/rovercore taxinet

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=12

bench: $(STAMP)
	$(BIN)/python benchmarks/solver_vs_hj_reachability.py

clean:
	rm -rf $(VENV) build *.egg-info src/*.egg-info
