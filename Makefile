# The two commands a new user runs on a fresh machine:
#   make demo   set up .venv and run the main job
#   make test   set up .venv and run ruff, mypy and the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# The project is installed editable in "strict" mode: setuptools links the mapped
# packages (rig/ as roller_rig.rig, control/ as roller_rig.control, ...) into
# build/__editable__.*, which mypy can follow. A new or removed file needs a new link
# tree, so the stamp carries a hash of the file list.
FILES  := $(shell find rig control plant drivers config -type f \( -name '*.py' -o -name '*.toml' -o -name '*.dbc' -o -name py.typed \) 2>/dev/null | sort | cksum | cut -d' ' -f1)
STAMP  := $(VENV)/.installed-$(FILES)

.PHONY: setup demo analyses test lint typecheck pytest clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	rm -rf build/__editable__.*
	$(BIN)/pip install --quiet -e '.[test]' --config-settings editable_mode=strict
	rm -f $(VENV)/.installed-*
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

# ruff, and the architecture contract (.importlinter): layers import only downwards.
lint: setup
	$(BIN)/ruff check .
	$(BIN)/lint-imports

typecheck: setup
	$(BIN)/mypy

# pytest exits 5 when it collected no test: that is a failure here too.
pytest: setup
	$(BIN)/pytest -q

test: lint typecheck pytest

clean:
	rm -rf $(VENV) build out .mypy_cache .ruff_cache .pytest_cache
