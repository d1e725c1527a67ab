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

# ---- make paper-figures (issue 4) -------------------------------------------------------------
# The paper's four experiments (SVC / VVC x static / dynamic NCPA): one Hydra multirun trains them
# (experiment=paper_*, run directories $(PAPER_DIR)/paper_<cor>_<mode>), a second evaluates them
# (each writes <run>/eval/<time>/ with summary.json and report.md), then `po4ncpa report` writes
# $(PAPER_DIR)/index.md beside them, every figure next to the paper's.
#   SCALE=default  the presets' budget, 20 min of training per experiment, eval=quick (measured time: README)
#   SCALE=paper    train.episodes=$(PAPER_TRAIN_EPISODES) per experiment and eval=paper (days on a CPU)
#   LAUNCHER=joblib  run each multirun's jobs in parallel (hydra/launcher=<LAUNCHER>)
#   PAPER_TRAIN_ARGS="..." / PAPER_EVAL_ARGS="sim.engine=torch ..."  more overrides for each step
SCALE ?= default
LAUNCHER ?=
PAPER_DIR ?= outputs/paper
PAPER_TRAIN_ARGS ?=
PAPER_EVAL_ARGS ?=
PAPER_TRAIN_EPISODES ?= 2000
PAPER_EXPERIMENTS := paper_svc_static,paper_vvc_static,paper_svc_dynamic,paper_vvc_dynamic
PAPER_TRAIN_default :=
PAPER_EVAL_default := eval=quick
PAPER_TRAIN_paper := train.episodes=$(PAPER_TRAIN_EPISODES) train.max_minutes=null
PAPER_EVAL_paper := eval=paper
PAPER_LAUNCH = $(if $(LAUNCHER),hydra/launcher=$(LAUNCHER),)

.PHONY: paper-figures
paper-figures: install
	@case "$(SCALE)" in default|paper) ;; *) echo "paper-figures: SCALE=$(SCALE): must be default or paper" >&2; exit 2;; esac
	@start=$$(date +%s); \
	$(VENV)/bin/po4ncpa train -m experiment=$(PAPER_EXPERIMENTS) $(PAPER_TRAIN_$(SCALE)) train.progress=lines \
	  hydra.sweep.dir=$(PAPER_DIR) 'hydra.sweep.subdir=$${hydra.runtime.choices.experiment}' $(PAPER_LAUNCH) $(PAPER_TRAIN_ARGS) && \
	$(VENV)/bin/po4ncpa evaluate -m experiment=$(PAPER_EXPERIMENTS) 'run=$(PAPER_DIR)/$${hydra:runtime.choices.experiment}' \
	  $(PAPER_EVAL_$(SCALE)) $(PAPER_LAUNCH) $(PAPER_EVAL_ARGS) && \
	$(VENV)/bin/po4ncpa report run=$(PAPER_DIR) && \
	echo "paper-figures: $(PAPER_DIR)/index.md ($$(( $$(date +%s) - start )) s, SCALE=$(SCALE))"

# ---- make bench-learning (issue 3) ------------------------------------------------------------
# Train PO4NCPA on the default configuration (N = 128, 54 modes, noise on; SVC static) for at most
# BENCH_MINUTES of wall time, then evaluate the final policy and the three baselines on the same
# BENCH_EVAL_EPISODES seeded screens and print residual RMS (nm) and Strehl for each.
# bench-learning-vvc: the same for the VVC. BENCH_ARGS="..." adds overrides.
BENCH_MINUTES ?= 30
BENCH_EVAL_EPISODES ?= 40
BENCH_ARGS ?=
BENCH_LEARNING = $(PY) -m po4ncpa_cli.bench_learning --minutes $(BENCH_MINUTES) --eval-episodes $(BENCH_EVAL_EPISODES) \
  ncpa=static sim.engine=torch train.num_envs=8 train.progress=lines $(BENCH_ARGS)

.PHONY: bench-learning bench-learning-vvc
bench-learning: install
	$(BENCH_LEARNING) coronagraph=svc

bench-learning-vvc: install
	$(BENCH_LEARNING) coronagraph=vvc
