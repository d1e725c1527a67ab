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
	@echo "make bench-learning  train PO4NCPA (CORONAGRAPH=svc|vvc NCPA=static|dynamic, BENCH_EPISODES or BENCH_MINUTES) and compare with the baselines"
	@echo "make paper-figures the paper's four experiments (SCALE=paper for the full protocol)"
	@echo "make wheel-check   build the wheel, install it in a fresh venv outside the repo, compose a config"

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(if $(TORCH_WHEEL),$(PIP) install -q "$(TORCH_WHEEL)",@echo "no local CPU torch wheel: pip picks torch from the index")
	$(PIP) install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

demo: install
	$(PY) -m po4ncpa_cli.tools.demo

# Two pytest-xdist workers (a file's tests stay on one worker, so its fixtures are built once),
# one BLAS and one torch thread each (tests/conftest.py): on a 2-core machine the suite then takes
# about half the time of one process.
test: install
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -n 2 --dist loadfile

test-slow: install
	$(PY) -m pytest -q -m slow

bench: install
	$(PY) -m po4ncpa_cli.tools.bench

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
#   SCALE=default  the presets' budget, 96 episodes of the optical-model agent, eval=quick (measured time: README)
#   SCALE=paper    train.episodes=$(PAPER_TRAIN_EPISODES) per experiment and eval=paper (days on a CPU)
#   LAUNCHER=joblib  run each multirun's jobs in parallel (hydra/launcher=<LAUNCHER>), one torch thread each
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
# In parallel, each job trains on one torch thread: two 2-thread trainings on 2 cores ran a
# dynamics step 6x slower than one thread each (docs/learning.md, "Wall time per episode").
PAPER_LAUNCH = $(if $(LAUNCHER),hydra/launcher=$(LAUNCHER),)
PAPER_THREADS = $(if $(LAUNCHER),train.torch_threads=1,)

.PHONY: paper-figures
paper-figures: install
	@case "$(SCALE)" in default|paper) ;; *) echo "paper-figures: SCALE=$(SCALE): must be default or paper" >&2; exit 2;; esac
	@start=$$(date +%s); \
	$(VENV)/bin/po4ncpa train -m experiment=$(PAPER_EXPERIMENTS) $(PAPER_TRAIN_$(SCALE)) $(PAPER_THREADS) train.progress=lines \
	  hydra.sweep.dir=$(PAPER_DIR) 'hydra.sweep.subdir=$${hydra.runtime.choices.experiment}' $(PAPER_LAUNCH) $(PAPER_TRAIN_ARGS) && \
	$(VENV)/bin/po4ncpa evaluate -m experiment=$(PAPER_EXPERIMENTS) 'run=$(PAPER_DIR)/$${hydra:runtime.choices.experiment}' \
	  $(PAPER_EVAL_$(SCALE)) $(PAPER_LAUNCH) $(PAPER_EVAL_ARGS) && \
	$(VENV)/bin/po4ncpa report run=$(PAPER_DIR) && \
	echo "paper-figures: $(PAPER_DIR)/index.md ($$(( $$(date +%s) - start )) s, SCALE=$(SCALE))"

# ---- make bench-learning: the learning laboratory ----------------------------------------------
# Train PO4NCPA (the default agent; BENCH_ARGS="agent=po4ncpa" for the CNN) on the default configuration (N = 128, 54 modes, noise on) of CORONAGRAPH (svc |
# vvc) and NCPA (static | dynamic), then evaluate the final policy and the three baselines on the
# same BENCH_EVAL_EPISODES seeded screens and print residual RMS, Strehl, modal RMSE per mode
# class (tip/tilt, odd, even), the share of commands on the clip, and the training wall time per
# episode split into simulation / acting / dynamics / policy / I/O.
# Budget: BENCH_EPISODES episodes (compare variants on the same screens and count) or, if empty,
# BENCH_MINUTES of wall time. BENCH_ARGS="..." adds overrides, e.g. BENCH_ARGS="agent=po4ncpa_paper".
#   make bench-learning CORONAGRAPH=vvc NCPA=dynamic BENCH_EPISODES=400
CORONAGRAPH ?= svc
NCPA ?= static
BENCH_MINUTES ?= 30
BENCH_EPISODES ?=
BENCH_EVAL_EPISODES ?= 40
BENCH_ARGS ?=
BENCH_LEARNING = $(PY) -m po4ncpa_cli.tools.bench_learning $(if $(BENCH_EPISODES),--episodes $(BENCH_EPISODES),--minutes $(BENCH_MINUTES)) \
  --eval-episodes $(BENCH_EVAL_EPISODES) sim.engine=torch train.num_envs=8 train.progress=lines $(BENCH_ARGS)

.PHONY: bench-learning bench-learning-vvc
bench-learning: install
	@case "$(CORONAGRAPH)" in svc|vvc) ;; *) echo "bench-learning: CORONAGRAPH=$(CORONAGRAPH): must be svc or vvc" >&2; exit 2;; esac
	@case "$(NCPA)" in static|dynamic) ;; *) echo "bench-learning: NCPA=$(NCPA): must be static or dynamic" >&2; exit 2;; esac
	$(BENCH_LEARNING) coronagraph=$(CORONAGRAPH) ncpa=$(NCPA)

bench-learning-vvc: CORONAGRAPH = vvc
bench-learning-vvc: bench-learning
