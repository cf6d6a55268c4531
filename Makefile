# The two commands a newcomer needs: `make serve` (set up, then start the main job) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: serve test setup

$(BIN)/.installed: pyproject.toml client/pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: the CPU build on local disk; a looser pin would pull a multi-GB CUDA build.
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]' -e ./client
	touch $@

setup: $(BIN)/.installed

serve: setup
	$(BIN)/pickbrain serve

test: setup
	$(BIN)/python -m pytest -q -rs
