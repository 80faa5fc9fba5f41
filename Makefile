# The two commands a new user runs on a fresh machine:
#   make demo   set up .venv and run the main job
#   make test   set up .venv and run ruff, mypy and the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: setup demo analyses test lint typecheck pytest clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

# The main job: plant simulator and daemon as two processes, the demo scenario, a plot.
demo: setup
	$(BIN)/rig demo

# The paper's analyses (Figures 5-9) as plots in out/.
analyses: setup
	$(BIN)/rig eig --plot out/eigenvalues.png --json out/eigenvalues.json
	$(BIN)/rig sim step --model linear --model nonlinear --v-roller 2 --plot out/step-2ms.png
	$(BIN)/rig sim step --model linear --model nonlinear --v-roller 6 --plot out/step-6ms.png
	$(BIN)/rig frf --model nonlinear --v-roller 2 --plot out/frf-2ms.png

lint: setup
	$(BIN)/ruff check .

typecheck: setup
	$(BIN)/mypy

# pytest exits 5 when it collected no test: that is a failure here too.
pytest: setup
	$(BIN)/pytest -q

test: lint typecheck pytest

clean:
	rm -rf $(VENV) out .mypy_cache .ruff_cache .pytest_cache
