# compo-offline: every target installs into .venv/ first (once; a stamp file remembers).
.DEFAULT_GOAL := help
.PHONY: help install test test-all test-slurm lint format bench demo splits clean

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# A CPU wheel of this release lies on machines of this kind; pinning it first keeps pip from
# resolving a multi-GB CUDA build. A torch already in $(VENV) (e.g. your GPU build) is kept.
TORCH_SPEC ?= torch==2.13.0

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -e ".[dev]"
	touch $(STAMP)

help: $(STAMP) ## Show the targets and the compo commands
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  make %-10s %s\n", $$1, $$2}'
	@echo
	@$(BIN)/compo --help

install: $(STAMP) ## Create .venv/ and install the project with its dev extras

test: $(STAMP) ## Run the default test suite (slow tests excluded)
	$(BIN)/python -m pytest

test-all: $(STAMP) ## Run every test, slow ones included (not the Slurm ones)
	$(BIN)/python -m pytest -m "not slurm"

test-slurm: $(STAMP) ## Run sweeps on a one-node Slurm started here (apt-installs slurm-wlm, munge)
	command -v slurmctld >/dev/null && command -v munged >/dev/null || \
		(apt-get update && apt-get install -y slurm-wlm munge)
	$(BIN)/python -m pytest -m slurm

lint: $(STAMP) ## ruff lint and format check, mypy
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy compo_offline

format: $(STAMP) ## Apply ruff fixes and formatting
	$(BIN)/ruff check --fix .
	$(BIN)/ruff format .

bench: $(STAMP) ## Run every scripts/bench_*.py (results go in BENCHMARKS.md)
	@for script in scripts/bench_*.py; do echo "== $$script"; $(BIN)/python $$script || exit 1; done

demo: $(STAMP) ## Run the whole pipeline, small (writes below runs/demo/)
	$(BIN)/compo demo

splits: $(STAMP) ## Regenerate the committed split lists in splits/
	$(BIN)/compo split out=splits

clean: ## Remove the virtual environment and caches
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache build dist
