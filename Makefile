# Two commands for a fresh clone:  `make demo`  and  `make test`.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test test-all models geoid bench clean

$(STAMP): setup.py package.xml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[ros,test]'
	touch $(STAMP)

# Idempotent: the exporter compares the manifest with its recipe and does nothing when fresh.
models: $(STAMP)
	$(VENV)/bin/anyvisloc export-models

# The EGM96 geoid grid (Debian's proj-data) that makes NavSatFix and MAVLink altitudes exact.
# Installed when missing and we are root (CI on a clean machine); otherwise a note, and the
# geoid tests skip while the nodes fall back to N = 0 with a wide vertical sigma.
GEOID_GRID := /usr/share/proj/egm96_15.gtx
geoid:
	@if [ -f $(GEOID_GRID) ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get install -y -qq proj-data >/dev/null || { apt-get update -qq && apt-get install -y -qq proj-data >/dev/null; }; \
	else \
		echo "note: $(GEOID_GRID) is missing; install it with: sudo apt-get install proj-data"; \
	fi

demo: models
	$(VENV)/bin/anyvisloc demo

test: models geoid
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -q -m "not slow" test

test-all: models geoid
	$(PY) -m pytest -q test

clean:
	rm -rf $(VENV) .build models cache runs demo
