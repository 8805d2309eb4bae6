# Set-up and the two entry points of the README. Only python3.11 is assumed.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# test processes (pytest-xdist, a file per worker): much of the suite is XLA compilation, which
# runs on one core, so two workers overlap it; each worker holds its own jax (GBs in the big tests)
TEST_WORKERS ?= 2

.PHONY: demo test docs bench clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[test,docs]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/rovercore taxinet

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=12 -n $(TEST_WORKERS) --dist loadfile

# the documentation site, into site/ (a warning is an error: broken links, unknown API names)
docs: $(STAMP)
	$(BIN)/mkdocs build --strict

bench: $(STAMP)
	$(BIN)/python benchmarks/solver_vs_hj_reachability.py

clean:
	rm -rf $(VENV) build site *.egg-info src/*.egg-info
