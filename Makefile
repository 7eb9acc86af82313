# camrl_jax: `make experiment TASKS=mt10` trains, `make test` tests; both set themselves up.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# make experiment options (empty = the default of camrl_jax.config.TrainConfig; each maps to
# one flag of experiments/run.py, whose --help lists every flag with its default)
TASKS ?=
ALGO ?=
EPOCHS ?=
SEED ?=
OUT ?=
ENVS ?=
PRESET ?=
INIT ?=
NET ?=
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
# make study: which pre-registered study (fix or transfer; experiments/study.py)
STUDY ?=
# make compare options
ALGOS ?= camrl,sac
SEEDS ?=
PRESETS ?=
DISTRAL_GRID ?=
BASELINE ?=
# make oracle: Ravens' oracle, test-seed episodes per task (experiments/oracle.py)
EPISODES ?=
# make demos: oracle demonstrations kept per task (experiments/demos.py); make experiment and
# make compare: a folder of make demos, trained on first (the imitation phase, README Ravens)
DEMOS ?=
# make figures: one or more run directories (seeds of one configuration)
RUN ?=
# any further flags, e.g. ARGS="--sac.batch-size 256 --camrl.mu1 0.1" (run.py --help)
ARGS ?=

# The variables each target takes; any other is refused, an unknown one (a typo such as EPOCH=3
# would otherwise run the defaults) and one the target does not use (`make study ALGO=sac` would
# otherwise run without it) alike. PYTHON (the interpreter that makes .venv) every target takes.
RUN_SETTING_VARS := TASKS EPOCHS SEED OUT ENVS NET INIT PRIOR KAPPA RADIUS OMEGA_THROUGH_ADAM \
	CURRICULUM CKPT_EVERY DEVICES OVERLAP EVAL_EPISODES FINAL_EVAL_EPISODES DEMOS
experiment_vars := $(RUN_SETTING_VARS) ALGO PRESET SEEDS RESUME ARGS
compare_vars := $(RUN_SETTING_VARS) ALGOS PRESET SEEDS PRESETS DISTRAL_GRID BASELINE ARGS
study_vars := STUDY TASKS EPOCHS SEEDS SEED OUT ENVS EVAL_EPISODES FINAL_EVAL_EPISODES ARGS
figures_vars := RUN
oracle_vars := TASKS EPISODES OUT
demos_vars := TASKS DEMOS OUT
bench_vars := TASKS
test_vars := TEST_WORKERS
USER_VARS := $(sort PYTHON $(experiment_vars) $(compare_vars) $(study_vars) $(figures_vars) \
	$(bench_vars) $(test_vars) $(oracle_vars) $(demos_vars))
BOOLEAN_VARS := OMEGA_THROUGH_ADAM RESUME OVERLAP DISTRAL_GRID
# (MAKEOVERRIDES splits a value with spaces into more words: only NAME=... words count)
given_vars := $(filter-out -%,$(foreach v,$(MAKEOVERRIDES),\
	$(if $(findstring =,$(v)),$(firstword $(subst =, ,$(subst :=,=,$(v)))))))
unknown_vars := $(filter-out $(USER_VARS),$(given_vars))
ifneq ($(strip $(unknown_vars)),)
$(error unknown variable $(unknown_vars); valid ones: $(USER_VARS) (see make help))
endif
goals := $(or $(MAKECMDGOALS),help)
taken_vars := $(sort PYTHON $(foreach g,$(goals),$($(g)_vars)))
unused_vars := $(sort $(filter-out $(taken_vars),$(given_vars)))
ifneq ($(strip $(unused_vars)),)
$(error make $(goals) does not take $(unused_vars); it takes $(taken_vars) (see make help))
endif
$(foreach v,$(BOOLEAN_VARS),$(if $(filter-out 1 0 true false yes no,$($(v))),\
	$(error invalid $(v)=$($(v)); it takes 1, 0, true, false, yes or no)))
is_true = $(filter 1 true yes,$(1))
is_false = $(filter 0 false no,$(1))
# `--flag value` if variable $(1) is set (flags not given keep the config's default, or the
# stored one of the run that OUT resumes)
flag = $(if $($(1)),$(2) $($(1)))
bool_flag = $(if $(call is_true,$($(1))),$(2),$(if $(call is_false,$($(1))),$(3)))

RUN_SETTINGS = $(call flag,TASKS,--tasks) $(call flag,EPOCHS,--epochs) $(call flag,OUT,--out) \
	$(call flag,ENVS,--envs) $(call flag,NET,--net) $(call flag,INIT,--init) \
	$(call flag,PRIOR,--camrl.prior) \
	$(call flag,CURRICULUM,--curriculum) $(call flag,KAPPA,--camrl.kappa) \
	$(call flag,RADIUS,--camrl.radius) \
	$(call bool_flag,OMEGA_THROUGH_ADAM,--camrl.omega-through-adam,--camrl.no-omega-through-adam) \
	$(call flag,EVAL_EPISODES,--eval-episodes) \
	$(call flag,FINAL_EVAL_EPISODES,--final-eval-episodes) $(call flag,SEED,--seed) \
	$(call flag,CKPT_EVERY,--ckpt-every) $(call flag,DEVICES,--devices) \
	$(call bool_flag,OVERLAP,--overlap,--no-overlap) $(call flag,DEMOS,--demos)
EXPERIMENT_ARGS = $(RUN_SETTINGS) $(call flag,ALGO,--algo) $(call flag,PRESET,--preset) \
	$(call flag,SEEDS,--seeds) $(call bool_flag,RESUME,--resume) $(ARGS)
COMPARE_ARGS = $(RUN_SETTINGS) --algos $(ALGOS) $(call flag,PRESET,--preset) \
	$(call flag,SEEDS,--seeds) $(call flag,PRESETS,--presets) \
	$(call bool_flag,DISTRAL_GRID,--distral-grid) $(call flag,BASELINE,--baseline) $(ARGS)

.PHONY: help setup test experiment compare study figures oracle demos bench lint format clean

help:
	@echo "make experiment   train one run (default: CAMRL on MT10, 150 epochs); writes runs/<name>/"
	@echo "make test         the test suite (jit disabled; pure tests also jitted)"
	@echo "make compare      several algorithms / presets, same tasks, seeds and budget; tables"
	@echo "make study        a pre-registered CAMRL-against-SAC study (TASKS=mt3 EPOCHS=30 SEEDS=5)"
	@echo "make figures      figures of RUN=\"<run> [<run> ...]\""
	@echo "make oracle       Ravens' oracle on test seeds (TASKS=ravens10 EPISODES=100): oracle.json"
	@echo "make demos        Ravens' oracle demonstrations (TASKS=ravens10 DEMOS=1000 OUT=runs/demos)"
	@echo "make bench        update and end-to-end throughput benchmarks"
	@echo "make lint|format  ruff; make setup: the .venv; make clean: remove it"
	@echo ""
	@echo "variables, as VAR=(default; meaning): empty = the default of camrl_jax.config, or of the"
	@echo "run OUT resumes; booleans take 1/0, true/false, yes/no:"
	@echo "  TASKS=(mt10; or a,b,c task names)  ALGO=(camrl)  EPOCHS=(150)  SEED=(0)  ENVS=(async)"
	@echo "  SEEDS=(1; n seeds one after another in OUT/seed<s>/)"
	@echo "  PRESET=(default; paper also sets EPOCHS=10000 SEEDS=5)"
	@echo "  OUT=(''; runs/<name>/; a run or a seed group alone resumes it)"
	@echo "  PRIOR=(''; or mt10)  KAPPA=(0.01; or the preset's)  RADIUS=(0.05; or the preset's)"
	@echo "  OMEGA_THROUGH_ADAM=(0)  CURRICULUM=(''; the suite's: mrcl on minigrid9, else none)"
	@echo "  CKPT_EVERY=(0; checkpoint every n epochs. 0 = at the first epoch end 10 min after the last)"
	@echo "  RESUME=(0; 1 takes the newest resumable run)  OVERLAP=(1)  NET=(paper; or metaworld)"
	@echo "  INIT=(shared; every task's networks from one draw, or independent)"
	@echo "  DEMOS=(''; experiment, compare: a folder of make demos, imitated first. demos: how many)"
	@echo "  STUDY=(fix; the study make study runs, or transfer)"
	@echo "  DEVICES=(0; the most devices that divide T. On CPU 1 for the shared-network ALGOs)"
	@echo "  EVAL_EPISODES=(10)  FINAL_EVAL_EPISODES=(50)  ALGOS=(camrl,sac)  PRESETS=('')"
	@echo "  DISTRAL_GRID=(0)  BASELINE=('')  RUN=('')  TEST_WORKERS=($(TEST_WORKERS))"
	@echo "  ARGS=(''; any further flags: .venv/bin/python experiments/run.py --help)"
	@echo "each target takes only its own (any other is refused):"
	@echo "  experiment: $(sort $(experiment_vars))"
	@echo "  compare: $(sort $(compare_vars))"
	@echo "  study: $(sort $(study_vars));  figures: $(figures_vars);  bench: $(bench_vars);  test: $(test_vars)"
	@echo "  oracle: $(sort $(oracle_vars));  demos: $(sort $(demos_vars))"
	@echo "exit status: the run's own (2 bad input, 1 NaN stop, 130/143 interrupted) with"
	@echo "  .venv/bin/python experiments/run.py; make reports any failure as 2 (GNU make's rule)"

setup: $(STAMP)

# Re-installs only when pyproject.toml changes. uv installs the project's 1 GB of wheels in
# about 40 s on a fresh machine, pip in about 75 (both downloading); pip installs them where uv
# cannot (uv reads no pip.conf: an index that only pip's configuration names). Both compile the
# bytecode at install, as pip does by default: where PYTHONDONTWRITEBYTECODE is set (these
# machines) a process never writes it, and every Python process of a run or of the test suite
# would compile JAX from source again (5.8 s an import instead of 2.7).
UV_VERSION := 0.13.15
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	($(PY) -m pip install --quiet uv==$(UV_VERSION) && \
		$(PY) -m uv pip install --quiet --compile-bytecode --python $(PY) -e '.[dev]') || \
		($(PY) -m pip install --quiet --upgrade pip && $(PY) -m pip install --quiet -e '.[dev]')
	touch $(STAMP)

# The whole suite with jit disabled (the user's requirement), every `pure` test also jitted in
# the same session (tests/conftest.py); one JAX compilation cache shared by the pytest workers
# and every subprocess, removed afterwards. TEST_WORKERS pytest processes in parallel
# (pytest-xdist; 1 = in this process), each given whole files: a file's tests share the ops,
# shapes and runs that a worker compiles once (9% less CPU than spreading single tests).
TEST_WORKERS ?= 2
PYTEST := $(PY) -m pytest $(if $(filter-out 1,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile)
test: setup
	@cache=$$(mktemp -d) && trap 'rm -rf "$$cache"' EXIT && \
	export JAX_COMPILATION_CACHE_DIR=$$cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
		JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0 && \
	echo "JAX_DISABLE_JIT=1 $(PYTEST) tests  (compilation cache: $$cache)" && \
	JAX_DISABLE_JIT=1 $(PYTEST) tests

experiment: setup
	$(PY) experiments/run.py $(strip $(EXPERIMENT_ARGS))

compare: setup
	$(PY) experiments/compare.py $(strip $(COMPARE_ARGS))

# make study: its own defaults (STUDY=fix TASKS=mt3 EPOCHS=30 SEEDS=5, experiments/study.py)
# unless given
STUDY_ARGS = $(call flag,STUDY,--study) $(call flag,TASKS,--tasks) $(call flag,EPOCHS,--epochs) $(call flag,SEEDS,--seeds) \
	$(call flag,SEED,--seed) $(call flag,OUT,--out) $(call flag,ENVS,--envs) \
	$(call flag,EVAL_EPISODES,--eval-episodes) \
	$(call flag,FINAL_EVAL_EPISODES,--final-eval-episodes) $(ARGS)
study: setup
	$(PY) experiments/study.py $(strip $(STUDY_ARGS))

figures: setup
	$(PY) experiments/figures.py $(RUN)

oracle: setup
	$(PY) experiments/oracle.py $(call flag,TASKS,--tasks) $(call flag,EPISODES,--episodes) \
		$(call flag,OUT,--out)

demos: setup
	$(PY) experiments/demos.py $(call flag,TASKS,--tasks) $(call flag,DEMOS,--demos) \
		$(call flag,OUT,--out)

bench: setup
	$(PY) experiments/bench.py update --tasks 10 --batch 128 --algo all
	$(PY) experiments/bench.py update --tasks 50 --batch 128
	$(PY) experiments/bench.py train --tasks $(or $(TASKS),mt10)

lint: setup
	$(VENV)/bin/ruff check camrl_jax experiments tests
	$(VENV)/bin/ruff format --check camrl_jax experiments tests

format: setup
	$(VENV)/bin/ruff format camrl_jax experiments tests
	$(VENV)/bin/ruff check --fix camrl_jax experiments tests

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
