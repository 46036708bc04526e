# Two entry points: `make train` and `make test`. Both create .venv on first use.
# Also: `make test-fast` (the unit tests, without the slow end-to-end runs) and
# `make lint` (ruff lint and format check, mypy).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: train test test-fast lint clean

$(STAMP): pyproject.toml
	test -d $(VENV) || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first, pinned to the release this machine has on disk, so that no
	# dependency resolution can pull a multi-GB CUDA build.
	$(BIN)/pip install --quiet "torch>=2.3,<2.14"
	$(BIN)/pip install --quiet -e ".[test,lint]"
	touch $(STAMP)

train: $(STAMP)
	$(BIN)/fedskill-secure train --epsilon 8

test: $(STAMP)
	$(BIN)/python -m pytest

test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV)
