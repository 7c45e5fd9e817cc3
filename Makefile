# Two commands for a fresh clone:  `make demo`  and  `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-all test-scale-deps models bench clean

$(STAMP): setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[ros,test]'
	touch $(STAMP)

# Idempotent: the exporter compares the manifest with its recipe and does nothing when fresh.
models: $(STAMP)
	$(VENV)/bin/anyvisloc export-models

demo: models
	$(VENV)/bin/anyvisloc demo

test: models
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q -m "not slow" test

# The optional Ray extra (anyvisloc evaluate/sweep --ray); `make test` runs its tests when it is
# installed and skips them, saying so, when not.  CI installs it (.ci/run).
test-scale-deps: $(STAMP)
	$(PY) -m pip install --quiet -e '.[scale]'

test-all: models
	$(PY) -m pytest -q test

clean:
	rm -rf $(VENV) .build models cache runs demo
