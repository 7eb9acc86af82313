# camrl_jax: `make experiment TASKS=mt10` trains, `make test` tests; both set themselves up.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# make experiment options (empty = the default of camrl_jax.config.TrainConfig)
TASKS ?= mt10
ALGO ?= camrl
EPOCHS ?=
SEED ?=
OUT ?=
ENVS ?=
PRESET ?=
PRIOR ?=
KAPPA ?=
RADIUS ?=
OMEGA_THROUGH_ADAM ?=
CURRICULUM ?=
CKPT_EVERY ?=
RESUME ?=
DEVICES ?=
OVERLAP ?=
EVAL_EPISODES ?=
FINAL_EVAL_EPISODES ?=
# make compare options
ALGOS ?= camrl,sac
SEEDS ?= 1
PRESETS ?=
DISTRAL_GRID ?=
BASELINE ?=
# make figures: one or more run directories (seeds of one configuration)
RUN ?=
# any further run.py flags, e.g. ARGS="--batch-size 256 --prefill 1000"
ARGS ?=

# Every variable a user may set on make's command line; any other is refused (a typo such as
# EPOCH=3 would otherwise run the defaults). `make help` lists them.
USER_VARS := TASKS ALGO EPOCHS SEED SEEDS OUT ENVS PRESET PRIOR KAPPA RADIUS OMEGA_THROUGH_ADAM \
	CURRICULUM CKPT_EVERY RESUME DEVICES OVERLAP EVAL_EPISODES FINAL_EVAL_EPISODES ALGOS PRESETS \
	DISTRAL_GRID BASELINE RUN ARGS TEST_WORKERS PYTHON
BOOLEAN_VARS := OMEGA_THROUGH_ADAM RESUME OVERLAP DISTRAL_GRID
# (MAKEOVERRIDES splits a value with spaces into more words: only NAME=... words count)
given_vars := $(filter-out -%,$(foreach v,$(MAKEOVERRIDES),\
	$(if $(findstring =,$(v)),$(firstword $(subst =, ,$(subst :=,=,$(v)))))))
unknown_vars := $(filter-out $(USER_VARS),$(given_vars))
ifneq ($(strip $(unknown_vars)),)
$(error unknown variable $(unknown_vars); valid ones: $(USER_VARS) (see make help))
endif
$(foreach v,$(BOOLEAN_VARS),$(if $(filter-out 1 0 true false yes no,$($(v))),\
	$(error invalid $(v)=$($(v)); it takes 1, 0, true, false, yes or no)))
is_true = $(filter 1 true yes,$(1))
is_false = $(filter 0 false no,$(1))

COMMON_ARGS = --tasks $(TASKS) $(if $(EPOCHS),--epochs $(EPOCHS)) $(if $(OUT),--out $(OUT)) \
	$(if $(ENVS),--envs $(ENVS)) $(if $(PRESET),--preset $(PRESET)) $(if $(PRIOR),--prior $(PRIOR)) \
	$(if $(CURRICULUM),--curriculum $(CURRICULUM)) \
	$(if $(KAPPA),--kappa $(KAPPA)) $(if $(RADIUS),--radius $(RADIUS)) \
	$(if $(call is_true,$(OMEGA_THROUGH_ADAM)),--omega-through-adam) \
	$(if $(EVAL_EPISODES),--eval-episodes $(EVAL_EPISODES)) \
	$(if $(FINAL_EVAL_EPISODES),--final-eval-episodes $(FINAL_EVAL_EPISODES))
EXPERIMENT_ARGS = $(COMMON_ARGS) --algo $(ALGO) $(if $(SEED),--seed $(SEED)) \
	$(if $(filter-out 1,$(SEEDS)),--seeds $(SEEDS)) $(if $(CKPT_EVERY),--ckpt-every $(CKPT_EVERY)) \
	$(if $(call is_true,$(RESUME)),--resume) $(if $(DEVICES),--devices $(DEVICES)) \
	$(if $(call is_false,$(OVERLAP)),--no-overlap) $(ARGS)

.PHONY: help setup test experiment compare study figures bench lint format clean

help:
	@echo "make experiment   train one run (default: CAMRL on MT10, 150 epochs); writes runs/<name>/"
	@echo "make test         the test suite (jit disabled; pure tests also jitted)"
	@echo "make compare      several algorithms / presets, same tasks, seeds and budget; tables"
	@echo "make study        the pre-registered CAMRL-against-SAC study (TASKS=mt3 EPOCHS=30 SEEDS=5)"
	@echo "make figures      figures of RUN=\"<run> [<run> ...]\""
	@echo "make bench        update and end-to-end throughput benchmarks"
	@echo "make lint|format  ruff; make setup: the .venv; make clean: remove it"
	@echo ""
	@echo "variables (empty = the default of camrl_jax.config; booleans take 1/0, true/false, yes/no):"
	@echo "  TASKS=$(TASKS)  ALGO=$(ALGO)  EPOCHS=(150)  SEED=(0)  SEEDS=$(SEEDS)  OUT=(runs/...)"
	@echo "  ENVS=(async)  PRESET=(default)  PRIOR=()  KAPPA=(preset)  RADIUS=(preset)"
	@echo "  OMEGA_THROUGH_ADAM=(0)  CURRICULUM=(suite default)  CKPT_EVERY=(about 10 min)"
	@echo "  RESUME=(0)  DEVICES=(all that divide T)  OVERLAP=(1)  EVAL_EPISODES=(10)"
	@echo "  FINAL_EVAL_EPISODES=(50)  ALGOS=$(ALGOS)  PRESETS=()  DISTRAL_GRID=(0)  BASELINE=()"
	@echo "  RUN=()  TEST_WORKERS=$(TEST_WORKERS)  ARGS=(more run.py flags: .venv/bin/python experiments/run.py --help)"

setup: $(STAMP)

# Re-installs only when pyproject.toml changes.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The whole suite with jit disabled (the user's requirement), every `pure` test also jitted in
# the same session (tests/conftest.py); one JAX compilation cache shared by the pytest workers
# and every subprocess, removed afterwards. TEST_WORKERS pytest processes in parallel
# (pytest-xdist; 1 = in this process).
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest $(if $(filter-out 1,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadgroup)
test: setup
	@cache=$$(mktemp -d) && trap 'rm -rf "$$cache"' EXIT && \
	export JAX_COMPILATION_CACHE_DIR=$$cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
		JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0 && \
	echo "JAX_DISABLE_JIT=1 $(PYTEST) tests  (compilation cache: $$cache)" && \
	JAX_DISABLE_JIT=1 $(PYTEST) tests

experiment: setup
	$(PY) experiments/run.py $(EXPERIMENT_ARGS)

compare: setup
	$(PY) experiments/compare.py $(COMMON_ARGS) --algos $(ALGOS) --seeds $(SEEDS) \
		$(if $(PRESETS),--presets $(PRESETS)) $(if $(call is_true,$(DISTRAL_GRID)),--distral-grid) \
		$(if $(BASELINE),--baseline $(BASELINE))

# make study: its own defaults (TASKS=mt3 EPOCHS=30 SEEDS=5) unless given on the command line
given = $(filter command line environment,$(origin $(1)))
study: setup
	$(PY) experiments/study.py $(if $(call given,TASKS),--tasks $(TASKS)) \
		$(if $(EPOCHS),--epochs $(EPOCHS)) $(if $(call given,SEEDS),--seeds $(SEEDS)) \
		$(if $(OUT),--out $(OUT)) $(if $(ENVS),--envs $(ENVS)) \
		$(if $(EVAL_EPISODES),--eval-episodes $(EVAL_EPISODES)) \
		$(if $(FINAL_EVAL_EPISODES),--final-eval-episodes $(FINAL_EVAL_EPISODES))

figures: setup
	$(PY) experiments/figures.py $(RUN)

bench: setup
	$(PY) experiments/bench.py update --tasks 10 --batch 128 --algo all
	$(PY) experiments/bench.py update --tasks 50 --batch 128
	$(PY) experiments/bench.py train --tasks $(TASKS)

lint: setup
	$(VENV)/bin/ruff check camrl_jax experiments tests
	$(VENV)/bin/ruff format --check camrl_jax experiments tests

format: setup
	$(VENV)/bin/ruff format camrl_jax experiments tests
	$(VENV)/bin/ruff check --fix camrl_jax experiments tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
