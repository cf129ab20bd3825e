# Two entry points, each doing its own set-up in a local virtual environment (pip only).
PYTHON ?= python3
VENV   := .venv
STAMP  := $(VENV)/.installed

.PHONY: demo test bench docs

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/qsa demo

# one worker per core, a test file per worker (module fixtures build once)
test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -n auto --dist loadfile

docs: $(STAMP)
	$(VENV)/bin/mkdocs serve

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(VENV)/bin/python $$b || exit 1; done
