# Two entry points: `make train` and `make test`. Both create .venv on first use.
# Also: `make test-fast` (the unit tests, without the slow end-to-end runs) and
# `make lint` (ruff lint and format check, mypy).
#
# Variables:
#   PYTHON=python3.11   the interpreter that creates .venv (Python 3.11 or newer)
#   TORCH_INDEX=URL     the index torch is installed from, e.g. the CPU-only build:
#                       make TORCH_INDEX=https://download.pytorch.org/whl/cpu train
#                       (on Linux the default PyPI torch is the CUDA build, several GB)
PYTHON ?= python3
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PIP_INSTALL := $(BIN)/pip install --progress-bar on

.PHONY: train test test-fast lint clean

# The virtual environment. Checked first: the interpreter is Python 3.11 or newer, and its
# venv module works (Debian and Ubuntu ship it separately, in python3-venv).
$(BIN)/pip:
	@version=$$($(PYTHON) -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null); \
	case "$$version" in \
	  3.1[1-9]|3.[2-9][0-9]) ;; \
	  "") echo "error: '$(PYTHON)' is not a working Python; fedskill-secure needs Python 3.11 or newer: make PYTHON=python3.11 (or the path of any Python >= 3.11)" >&2; exit 1 ;; \
	  *) echo "error: '$(PYTHON)' is Python $$version; fedskill-secure needs Python 3.11 or newer: make PYTHON=python3.11 (or the path of any Python >= 3.11)" >&2; exit 1 ;; \
	esac; \
	echo "==> creating $(VENV) with $(PYTHON), Python $$version (about 20 s)"; \
	rm -rf $(VENV); \
	$(PYTHON) -m venv $(VENV) && test -x $(BIN)/pip || { \
	  rm -rf $(VENV); \
	  echo "error: '$(PYTHON) -m venv' failed; on Debian/Ubuntu install the venv module: sudo apt install python3-venv (or python$$version-venv)" >&2; \
	  exit 1; }

# Four installs, each announced with what it installs and how long it took on a first
# install from a fresh clone on a busy 2-core machine (README.md, "Install"). torch goes
# first, on its own, so that TORCH_INDEX decides which build is installed and no later
# dependency resolution pulls another one.
$(STAMP): pyproject.toml requirements/sepsis.txt | $(BIN)/pip
	@echo "==> [1/4] upgrading pip (about 10 s)"
	$(PIP_INSTALL) --upgrade pip
	@echo "==> [2/4] installing torch$(if $(TORCH_INDEX), from $(TORCH_INDEX)) (about 2.5 min from a local wheel; a download is about 200 MB for the CPU-only build, several GB for the CUDA build PyPI serves on Linux)"
	@$(if $(TORCH_INDEX),:,echo "    for the CPU-only build: make TORCH_INDEX=https://download.pytorch.org/whl/cpu")
	$(PIP_INSTALL)$(if $(TORCH_INDEX), --index-url $(TORCH_INDEX)) "torch>=2.3,<2.14"
	@echo "==> [3/4] installing fedskill-secure and its dependencies: opacus, cryptography, scikit-learn, dp-accounting, matplotlib, pytest, ruff, mypy, ... (about 2 min)"
	$(PIP_INSTALL) -e ".[test,lint]"
	@echo "==> [4/4] installing the sepsis cohort's MDP (icu-sepsis, 2 MB, without its gym dependencies; about 5 s)"
	$(PIP_INSTALL) --no-deps -r requirements/sepsis.txt
	@touch $(STAMP)
	@echo "==> installed in $(VENV)"

train: $(STAMP)
	$(BIN)/fedskill-secure train --epsilon 8

# One test worker per core (pytest-xdist); a file's tests stay on one worker, so that its
# module fixtures (trained runs) are built once. One torch thread per worker: two workers of
# torch's default two threads each on two cores made the suite 1.4x slower (464 s against 327 s).
PYTEST := OMP_NUM_THREADS=1 $(BIN)/python -m pytest -n auto --dist loadfile

test: $(STAMP)
	$(PYTEST)

test-fast: $(STAMP)
	$(PYTEST) -m "not slow"

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

clean:
	rm -rf $(VENV)
