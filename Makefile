# Each target bootstraps .venv when missing; torch is pinned through constraints.txt (CPU build).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test bench lint format docs clean

$(BIN)/ccmbrl-installed: pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -c constraints.txt -e ".[dev]"
	touch $@

venv: $(BIN)/ccmbrl-installed

demo: $(BIN)/ccmbrl-installed
	$(BIN)/ccmbrl demo

test: $(BIN)/ccmbrl-installed
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/python -m pytest

bench: $(BIN)/ccmbrl-installed
	$(BIN)/python benchmarks/run_all.py

lint: $(BIN)/ccmbrl-installed
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

docs: $(BIN)/ccmbrl-installed
	$(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) build dist *.egg-info site
