# The README's two commands: `make demo` (install + main job) and `make test` (install + tests).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: setup demo test lint bench bench-deps clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# CPU wheel of torch (lies on this machine's disk; elsewhere a normal PyPI install)
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[test,metadrive,ray]"
	# MetaDrive's assets: downloaded when possible, else its physics-only mode (says which)
	$(VENV)/bin/hmarl metadrive-setup
	touch $(STAMP)

setup: $(STAMP)

lint: setup
	$(VENV)/bin/ruff check hmarl_cbf tests

test: setup lint
	$(VENV)/bin/hmarl verify-install
	$(PY) -m pytest -q -n auto

demo: setup
	$(VENV)/bin/hmarl demo

# The other QP layers compared by `hmarl bench qp` (qpth declares numpy<2 but runs on numpy 2).
bench-deps: setup
	$(PIP) install -q -e ".[test,metadrive,ray,bench]"
	$(PIP) install -q --no-deps qpth==0.0.18

bench: bench-deps
	$(VENV)/bin/hmarl bench qp --json results/bench_qp.json

clean:
	rm -rf $(VENV) results runs
