# Two commands for a fresh clone:  `make demo`  and  `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-all models bench clean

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

test-all: models
	$(PY) -m pytest -q test

clean:
	rm -rf $(VENV) .build models cache runs demo
