# po4ncpa: set-up, demo, tests and benchmarks. `make help` lists the targets.
SHELL := /bin/bash
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
# A CPU-only PyTorch wheel on local disk, if the machine has one (avoids a multi-GB CUDA build
# on machines without a GPU); elsewhere pip installs the normal build from PyPI.
TORCH_WHEEL ?= $(firstword $(wildcard /opt/wheels/torch-*+cpu-cp$(shell $(PYTHON) -c 'import sys; print(f"{sys.version_info[0]}{sys.version_info[1]}")' 2>/dev/null)-*.whl))

.PHONY: help install demo test test-slow bench wheel-check clean

help:
	@echo "make demo          set up .venv and run the main job (train, evaluate, report) on the small default config"
	@echo "make test          run the default (fast) test suite"
	@echo "make test-slow     run the slow physics and learning tests"
	@echo "make bench         simulation speed and memory: torch vs HCIPy engines"
	@echo "make bench-learning  train PO4NCPA on SVC static (<= 30 min CPU) and compare with the baselines"
	@echo "make paper-figures the paper's four experiments (SCALE=paper for the full protocol)"
	@echo "make wheel-check   build the wheel, install it in a fresh venv outside the repo, compose a config"

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(if $(TORCH_WHEEL),$(PIP) install -q "$(TORCH_WHEEL)",@echo "no local CPU torch wheel: pip picks torch from the index")
	$(PIP) install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(PY) -m po4ncpa_cli.demo

test: install
	$(PY) -m pytest -q

test-slow: install
	$(PY) -m pytest -q -m slow

bench: install
	$(PY) -m po4ncpa_cli.bench

wheel-check: install
	rm -rf build/wheel-check && mkdir -p build/wheel-check
	$(PY) -m build --wheel --outdir build/wheel-check/dist . >/dev/null
	$(PYTHON) -m venv build/wheel-check/venv
	$(if $(TORCH_WHEEL),build/wheel-check/venv/bin/pip install -q "$(TORCH_WHEEL)",)
	build/wheel-check/venv/bin/pip install -q build/wheel-check/dist/po4ncpa-*.whl
	cd /tmp && $(CURDIR)/build/wheel-check/venv/bin/po4ncpa train --cfg job coronagraph=vvc ncpa=dynamic | grep -E "^  type: vvc|^  mode: dynamic"
	@echo "wheel-check: the installed wheel found its configs"

clean:
	rm -rf build dist *.egg-info .pytest_cache
